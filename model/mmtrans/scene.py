"""mmTransformer's inputs from a collated batch of shard windows (``model.qcnet.batch.collate``).

The windows are the ones every base reads (``pipeline.shards.windows.cut_window``); this
module turns them into mmTransformer's target-centric scenes, following its public
preprocessing (``lib/dataset``) where it states a rule:

- one scene per target agent, in the target's frame: origin at its position at the current
  step, rotated by its heading there so that it drives along +x (the public code fits a
  "straighten" angle to the last steps instead; the window's heading is already smoothed);
- agents: the target first, then every agent of its window within ``object_radius`` of it
  (56 m) and seen at the current step, with at least ``min_history`` valid history steps
  (the public code keeps agents observed at more than 3 steps);
- history [A, T-1, 4]: per pair of consecutive steps the displacement, the pair's mean time
  since the window's first step, and whether both steps were observed (displacement 0
  otherwise, as the public code's edge padding gives);
- lanes: the window's lane polygons (the shards selected them around the focal agent), each
  centerline resampled to ``lane_points`` (10) points, with the public code's attribute
  codes: intersection 1 / 2, turn direction 1 none / 2 left / 3 right, traffic control
  1 / 2 (lanes of a map without the last two, AV2's, get 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from model.errors import InputError
from model.mmtrans.config import MMTransConfig

# Vocabulary indices of the window features (``pipeline.shards.vocab``, the reference's
# order): polygon type PEDESTRIAN, is_intersection "True", point side CENTER, turn
# direction LEFT / RIGHT, traffic control "True".
_PEDESTRIAN_POLYGON = 3
_INTERSECTION = 0
_CENTER_SIDE = 2
_TURN_LEFT, _TURN_RIGHT = 1, 2
_CONTROLLED = 0


@dataclass(frozen=True)
class SceneRules:
    """The public preprocessing's thresholds."""

    object_radius: float = 56.0  # m, OBJ_RADIUS
    min_history: int = 3  # valid history steps of a neighbour
    lane_points: int = 10  # lane_length
    step_seconds: float = 0.1  # 10 Hz, AV1's and AV2's rate


class MMTransScenes(NamedTuple):
    """``MMTransformer.forward``'s inputs for B targets, and how to map its outputs back."""

    history: Tensor  # [B, A, T-1, 4]
    position: Tensor  # [B, A, 2]
    lanes: Tensor  # [B, L, P, 5]
    agent_mask: Tensor  # [B, A]
    lane_mask: Tensor  # [B, L]
    target_rows: Tensor  # [B] the targets' agent rows in the collated batch
    origin: Tensor  # [B, 2] the targets' positions at the current step
    theta: Tensor  # [B] the targets' headings there (the scene's rotation)
    future: Tensor  # [B, F, 2] the targets' future in their scene's frame
    future_mask: Tensor  # [B, F] which future steps are observed

    def to_world(self, local: Tensor) -> Tensor:
        """[B, ..., 2] points in each target's frame -> the batch's (city) frame."""
        cos, sin = torch.cos(self.theta), torch.sin(self.theta)
        shape = (-1,) + (1,) * (local.dim() - 2)
        x, y = local[..., 0], local[..., 1]
        world = torch.stack([cos.view(shape) * x - sin.view(shape) * y,
                             sin.view(shape) * x + cos.view(shape) * y], dim=-1)
        return world + self.origin.view(*shape, 2)


def _to_frame(points: Tensor, origin: Tensor, theta: Tensor) -> Tensor:
    """[..., 2] points -> the frame at ``origin`` [2] rotated by ``theta`` (0-d)."""
    cos, sin = torch.cos(theta), torch.sin(theta)
    d = points - origin
    return torch.stack([cos * d[..., 0] + sin * d[..., 1], -sin * d[..., 0] + cos * d[..., 1]],
                       dim=-1)


def resample(line: Tensor, num: int) -> Tensor:
    """[K, 2] polyline -> [num, 2] points at equal arc length (its ends kept)."""
    if line.shape[0] == num:
        return line
    step = torch.linalg.vector_norm(line[1:] - line[:-1], dim=-1)
    along = torch.cat([step.new_zeros(1), torch.cumsum(step, 0)])
    if along[-1] <= 0:
        return line[:1].expand(num, 2).clone()
    wanted = torch.linspace(0, float(along[-1]), num, dtype=line.dtype, device=line.device)
    right = torch.searchsorted(along, wanted).clamp(1, line.shape[0] - 1)
    left = right - 1
    span = (along[right] - along[left]).clamp(min=1e-9)
    w = ((wanted - along[left]) / span).clamp(0, 1).unsqueeze(-1)
    return line[left] * (1 - w) + line[right] * w


def _centerlines(batch: dict, scene: int) -> tuple[list[Tensor], Tensor]:
    """The lane polygons of ``scene``: their centerline points (city frame) and indices."""
    polygons = torch.nonzero((batch["map_polygon__batch"] == scene)
                             & (batch["map_polygon__type"] != _PEDESTRIAN_POLYGON)).flatten()
    point, polygon = batch["map_point__to__map_polygon__edge_index"]
    centre = batch["map_point__side"][point] == _CENTER_SIDE
    lines = []
    for p in polygons.tolist():
        rows = point[centre & (polygon == p)]
        start = batch["map_point__position"][rows, :2]
        angle = batch["map_point__orientation"][rows]
        length = batch["map_point__magnitude"][rows]
        end = start[-1] + length[-1] * torch.stack([torch.cos(angle[-1]), torch.sin(angle[-1])])
        lines.append(torch.cat([start, end.unsqueeze(0)]))
    return lines, polygons


def _lane_attributes(batch: dict, polygons: Tensor) -> Tensor:
    """[L, 3] the public codes of intersection, turn direction, traffic control."""
    ones = torch.ones(len(polygons))
    inter = torch.where(batch["map_polygon__is_intersection"][polygons] == _INTERSECTION,
                        2.0, 1.0)
    turn, control = ones, ones
    if "map_polygon__turn_direction" in batch:
        code = batch["map_polygon__turn_direction"][polygons]
        turn = torch.where(code == _TURN_LEFT, 2.0, torch.where(code == _TURN_RIGHT, 3.0, 1.0))
        control = torch.where(batch["map_polygon__traffic_control"][polygons] == _CONTROLLED,
                              2.0, 1.0)
    return torch.stack([inter, turn, control], dim=-1)


def build_scenes(batch: dict, config: MMTransConfig, targets: Tensor,
                 rules: SceneRules = SceneRules()) -> MMTransScenes:
    """mmTransformer scenes for the agent rows ``targets`` [B] of a collated window batch.

    Raises ``InputError`` if the windows' history is not the model's, or a target is not
    valid at its current step.
    """
    positions, heading = batch["agent__position"], batch["agent__heading"]
    valid = batch["agent__valid_mask"]
    steps = config.history_steps
    if positions.shape[1] < steps + config.future_steps:
        raise InputError(f"windows of {positions.shape[1]} steps; mmTransformer needs "
                         f"{steps} observed and {config.future_steps} predicted")
    current = steps - 1
    if not bool(valid[targets, current].all()):
        raise InputError("every target must be observed at its current step and the one before")
    times = (torch.arange(1, steps, dtype=positions.dtype) - 0.5) * rules.step_seconds
    scenes = []
    for target in targets.tolist():
        scene = int(batch["agent__batch"][target])
        origin, theta = positions[target, current, :2], heading[target, current]
        rows = torch.nonzero(batch["agent__batch"] == scene).flatten()
        rows = rows[rows != target]
        near = torch.linalg.vector_norm(positions[rows, current, :2] - origin, dim=-1)
        keep = (valid[rows, current] & (near <= rules.object_radius)
                & (valid[rows, 1:steps].sum(-1) >= rules.min_history))
        agents = torch.cat([torch.tensor([target]), rows[keep]])
        local = _to_frame(positions[agents, :, :2], origin, theta)  # [A, T+F, 2]
        pair = valid[agents, 1:steps]  # [A, T-1]
        step = (local[:, 1:steps] - local[:, :steps - 1]) * pair.unsqueeze(-1)
        history = torch.cat([step, times.expand(len(agents), -1).unsqueeze(-1),
                             pair.unsqueeze(-1).to(step.dtype)], dim=-1)
        lines, polygons = _centerlines(batch, scene)
        attributes = _lane_attributes(batch, polygons)
        lanes = [torch.cat([_to_frame(resample(line, rules.lane_points), origin, theta),
                            attributes[i].expand(rules.lane_points, 3)], dim=-1)
                 for i, line in enumerate(lines)]
        future = local[0, steps:steps + config.future_steps]
        future_mask = batch["agent__predict_mask"][target, steps:steps + config.future_steps]
        scenes.append((history, local[:, current], lanes, origin, theta, future, future_mask))
    return _pad(scenes, targets, rules.lane_points, config)


def _pad(scenes: list, targets: Tensor, lane_points: int, config: MMTransConfig
         ) -> MMTransScenes:
    num_agents = max(s[0].shape[0] for s in scenes)
    num_lanes = max(max(len(s[2]) for s in scenes), 1)
    b, dtype = len(scenes), scenes[0][0].dtype
    history = torch.zeros(b, num_agents, config.motion_steps, config.motion_dim, dtype=dtype)
    position = torch.zeros(b, num_agents, 2, dtype=dtype)
    lanes = torch.zeros(b, num_lanes, lane_points, config.lane_point_dim, dtype=dtype)
    agent_mask = torch.zeros(b, num_agents, dtype=torch.bool)
    lane_mask = torch.zeros(b, num_lanes, dtype=torch.bool)
    for i, (h, pos, lane_list, *_) in enumerate(scenes):
        history[i, :len(h)], position[i, :len(h)], agent_mask[i, :len(h)] = h, pos, True
        if lane_list:
            lanes[i, :len(lane_list)] = torch.stack(lane_list)
            lane_mask[i, :len(lane_list)] = True
    stack = [torch.stack([s[k] for s in scenes]) for k in (3, 4, 5, 6)]
    return MMTransScenes(history, position, lanes, agent_mask, lane_mask, targets.clone(),
                         *stack)
