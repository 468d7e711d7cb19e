"""QCNet: the frozen base model of temporal ensembling (spec sections 3-5)."""

from __future__ import annotations

from torch import Tensor, nn

from model.qcnet.config import QCNetConfig
from model.qcnet.modules.decoder import QCNetDecoder
from model.qcnet.modules.encoder import QCNetEncoder


class QCNet(nn.Module):
    """Encoder and decoder with the reference's parameter names (``encoder.*``, ``decoder.*``).

    ``model.encoder(batch)`` gives the scene encoding and ``model.decoder(batch, scene)`` the
    predictions, so callers can cache the first and re-run the second.
    """

    def __init__(self, config: QCNetConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = QCNetEncoder(config)
        self.decoder = QCNetDecoder(config)

    def forward(self, batch: dict) -> dict[str, Tensor]:
        """Collated batch (``model.qcnet.batch.collate``) -> outputs.

        Returns x_a [A, T, H], x_pl [P, H], mode_queries [A, K, H], loc_propose,
        scale_propose, loc_refine, scale_refine [A, K, F, 2] (each agent's frame at step
        T-1) and pi [A, K] (mode logits).
        """
        scene = self.encoder(batch)
        return {**scene, **self.decoder(batch, scene)}
