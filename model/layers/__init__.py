"""Reusable network layers of QCNet."""

from model.layers.attention_layer import AttentionLayer
from model.layers.fourier_embedding import FourierEmbedding
from model.layers.mlp_layer import MLPLayer

__all__ = ["AttentionLayer", "FourierEmbedding", "MLPLayer"]
