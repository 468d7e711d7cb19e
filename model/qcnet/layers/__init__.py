"""Reusable network layers of QCNet."""

from model.qcnet.layers.attention_layer import AttentionLayer
from model.qcnet.layers.fourier_embedding import FourierEmbedding
from model.qcnet.layers.mlp_layer import MLPLayer

__all__ = ["AttentionLayer", "FourierEmbedding", "MLPLayer"]
