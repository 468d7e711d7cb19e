"""mmTransformer (Liu et al., CVPR 2021), a second base network, loadable from the public
model code's ``state_dict`` (decisionforce/mmTransformer)."""

from model.mmtrans.config import MMTransConfig
from model.mmtrans.keys import convert_public_state_dict, public_key
from model.mmtrans.mmtransformer import (
    MMTransformer,
    MMTransOutput,
    check_inputs,
    lengths_to_mask,
    public_inputs,
)

__all__ = [
    "MMTransConfig",
    "MMTransOutput",
    "MMTransformer",
    "check_inputs",
    "convert_public_state_dict",
    "lengths_to_mask",
    "public_inputs",
    "public_key",
]
