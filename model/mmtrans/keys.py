"""Names of the public mmTransformer's ``state_dict`` entries in ours.

The public model (``mmTrans`` holding ``subgraph`` and ``stacked_transformer = STF``) names
modules by position (``sublayer.1``, ``linears.2``, ``fusion1``); ours by role. The mapping
(``public -> ours``), with ``{i}`` a layer index:

    subgraph.layer_seq.lmlp_{i}.mlp.0          map_aggregator.lane_subgraph.layers.{i}.linear
    subgraph.layer_seq.lmlp_{i}.mlp.1          map_aggregator.lane_subgraph.layers.{i}.norm
    stacked_transformer. +
      query_embed                              proposal_queries
      pos_emb.{0,1,3}                          position_embedding.mlp.{0,1,3}
      hist_tf.src_embed.0.lut                  motion_extractor.step_embedding
      hist_tf.encoder / hist_tf.decoder        motion_extractor.encoder / .decoder      (*)
      fusion1.{0,1,3}                          motion_extractor.position_fusion.mlp.{0,1,3}
      lane_emb.lut                             map_aggregator.lane_embedding
      lane_enc / lane_dec                      map_aggregator.encoder / .decoder        (*)
      dist_emb.{0,1,3}                         social_constructor.proposal_summary.mlp.{0,1,3}
      fusion2.{0,1,3}                          social_constructor.position_fusion.mlp.{0,1,3}
      social_enc                               social_constructor.encoder               (*)
      prediction_header.reg_mlp.{0,1,3,4}      head.trajectory.{0,1,3,4}
      prediction_header.cls_FFN.w_1 / w_2      head.confidence_ff.inner / .outer
      prediction_header.classification_layer   head.confidence

(*) inside an encoder or decoder:

    norm                                       final_norm
    layers.{i}.self_attn.linears.{0,1,2,3}     layers.{i}.self_attn.{to_q,to_k,to_v,to_out}
    layers.{i}.src_attn.linears.{0,1,2,3}      layers.{i}.cross_attn.{to_q,to_k,to_v,to_out}
    layers.{i}.feed_forward.w_1 / w_2          layers.{i}.feed_forward.inner / .outer
    layers.{i}.sublayer.{0,1}.norm  (encoder)  layers.{i}.{self_attn_norm,feed_forward_norm}
    layers.{i}.sublayer.{0,1,2}.norm (decoder) layers.{i}.{self_attn_norm,cross_attn_norm,
                                                           feed_forward_norm}

Not carried over: ``stacked_transformer.social_dec.*`` and
``stacked_transformer.prediction_header.dis_emb.*`` (built by the public model, never called
by its forward) and the buffer ``stacked_transformer.hist_tf.src_embed.1.pe`` (the sinusoidal
table [5000, 128], which ours computes for the steps it needs).
"""

from __future__ import annotations

import re
from collections.abc import Mapping

from torch import Tensor

from model.errors import InputError

POSITIONAL_TABLE_KEY = "stacked_transformer.hist_tf.src_embed.1.pe"
#: Public modules the public forward never calls.
UNUSED_PUBLIC_PREFIXES = (
    "stacked_transformer.social_dec.",
    "stacked_transformer.prediction_header.dis_emb.",
)

_ST = "stacked_transformer."
_BLOCKS = (  # (public prefix, our prefix, sub-layer norms in order)
    (_ST + "hist_tf.encoder.", "motion_extractor.encoder.", ("self_attn", "feed_forward")),
    (_ST + "hist_tf.decoder.", "motion_extractor.decoder.",
     ("self_attn", "cross_attn", "feed_forward")),
    (_ST + "lane_enc.", "map_aggregator.encoder.", ("self_attn", "feed_forward")),
    (_ST + "lane_dec.", "map_aggregator.decoder.", ("self_attn", "cross_attn", "feed_forward")),
    (_ST + "social_enc.", "social_constructor.encoder.", ("self_attn", "feed_forward")),
)
_MODULES = (  # (public prefix, our prefix), outside the transformer blocks
    (_ST + "query_embed.", "proposal_queries."),
    (_ST + "pos_emb.", "position_embedding.mlp."),
    (_ST + "hist_tf.src_embed.0.lut.", "motion_extractor.step_embedding."),
    (_ST + "fusion1.", "motion_extractor.position_fusion.mlp."),
    (_ST + "lane_emb.lut.", "map_aggregator.lane_embedding."),
    (_ST + "dist_emb.", "social_constructor.proposal_summary.mlp."),
    (_ST + "fusion2.", "social_constructor.position_fusion.mlp."),
    (_ST + "prediction_header.reg_mlp.", "head.trajectory."),
    (_ST + "prediction_header.cls_FFN.w_1.", "head.confidence_ff.inner."),
    (_ST + "prediction_header.cls_FFN.w_2.", "head.confidence_ff.outer."),
    (_ST + "prediction_header.classification_layer.", "head.confidence."),
)
_PROJECTIONS = ("to_q", "to_k", "to_v", "to_out")
_SUBGRAPH = re.compile(r"subgraph\.layer_seq\.lmlp_(\d+)\.mlp\.([01])\.(weight|bias)")
_LAYER = re.compile(r"layers\.(\d+)\.(.+)")


def _block_key(rest: str, norms: tuple[str, ...]) -> str | None:
    """A key inside one public encoder/decoder (after its prefix) -> ours, or None."""
    if rest.startswith("norm."):
        return "final_norm." + rest[len("norm."):]
    match = _LAYER.fullmatch(rest)
    if match is None:
        return None
    index, inner = match.groups()
    parts = inner.split(".")
    if parts[0] in ("self_attn", "src_attn") and len(parts) == 4 and parts[1] == "linears":
        attn = "self_attn" if parts[0] == "self_attn" else "cross_attn"
        if attn in norms and parts[2].isdigit() and int(parts[2]) < len(_PROJECTIONS):
            return f"layers.{index}.{attn}.{_PROJECTIONS[int(parts[2])]}.{parts[3]}"
    elif parts[0] == "feed_forward" and len(parts) == 3 and parts[1] in ("w_1", "w_2"):
        return f"layers.{index}.feed_forward.{'inner' if parts[1] == 'w_1' else 'outer'}." \
            + parts[2]
    elif parts[0] == "sublayer" and len(parts) == 4 and parts[2] == "norm" \
            and parts[1].isdigit() and int(parts[1]) < len(norms):
        return f"layers.{index}.{norms[int(parts[1])]}_norm.{parts[3]}"
    return None


def public_key(key: str) -> str | None:
    """Our name for the public ``state_dict`` key ``key``; None for the entries we drop.

    Raises ``KeyError`` for a key the public model does not have.
    """
    if key == POSITIONAL_TABLE_KEY or key.startswith(UNUSED_PUBLIC_PREFIXES):
        return None
    match = _SUBGRAPH.fullmatch(key)
    if match:
        index, part, leaf = match.groups()
        return f"map_aggregator.lane_subgraph.layers.{index}." \
            f"{'linear' if part == '0' else 'norm'}.{leaf}"
    for public, ours, norms in _BLOCKS:
        if key.startswith(public):
            mapped = _block_key(key[len(public):], norms)
            if mapped is not None:
                return ours + mapped
            break
    for public, ours in _MODULES:
        if key.startswith(public):
            return ours + key[len(public):]
    raise KeyError(key)


def convert_public_state_dict(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The public model's ``state_dict`` under our names (dropped entries left out)."""
    out: dict[str, Tensor] = {}
    unknown = []
    for key, value in state_dict.items():
        try:
            mapped = public_key(key)
        except KeyError:
            unknown.append(key)
            continue
        if mapped is not None:
            out[mapped] = value
    if unknown:
        shown = ", ".join(unknown[:5]) + (f" (+{len(unknown) - 5} more)" if len(unknown) > 5
                                          else "")
        raise InputError(f"not keys of the public mmTransformer: {shown}")
    return out
