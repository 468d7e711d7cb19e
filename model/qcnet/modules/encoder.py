"""Scene encoder: the map encoder followed by the agent encoder."""

from __future__ import annotations

from torch import Tensor, nn

from model.qcnet.config import QCNetConfig
from model.qcnet.modules.agent_encoder import AgentEncoder
from model.qcnet.modules.map_encoder import MapEncoder


class QCNetEncoder(nn.Module):
    """Batch -> scene encoding ``{"x_pl": [P, H], "x_a": [A, T, H]}``."""

    def __init__(self, config: QCNetConfig) -> None:
        super().__init__()
        self.map_encoder = MapEncoder(config)
        self.agent_encoder = AgentEncoder(config)

    def forward(self, batch: dict) -> dict[str, Tensor]:
        x_pl = self.map_encoder(batch)
        x_a = self.agent_encoder(batch, x_pl)
        return {"x_pl": x_pl, "x_a": x_a}
