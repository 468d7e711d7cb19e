"""The reference loss against a straightforward per-agent loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model.qcnet.config import QCNetConfig
from model.qcnet.losses import agent_frame_targets, qcnet_loss
from model.variant import TOTAL_STEPS

T, F, K = 5, 6, 3
CONFIG = QCNetConfig(num_historical_steps=T, num_future_steps=F, num_modes=K,
                     num_recurrent_steps=3, num_t2m_steps=T)


def random_case(seed: int, num_agents: int = 7):
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn(num_agents, T + F, 3, generator=g) * 20
    head = (torch.rand(num_agents, T + F, generator=g) - 0.5) * 6
    predict = torch.rand(num_agents, T + F, generator=g) > 0.3
    predict[:, :T] = False
    predict[0] = False  # an agent with nothing to predict
    predict[1, T:-1] = False  # only the last step
    batch = {"agent__position": pos, "agent__heading": head, "agent__predict_mask": predict}
    outputs = {
        "loc_propose": torch.randn(num_agents, K, F, 2, generator=g) * 10,
        "scale_propose": torch.rand(num_agents, K, F, 2, generator=g) + 0.1,
        "loc_refine": torch.randn(num_agents, K, F, 2, generator=g) * 10,
        "scale_refine": torch.rand(num_agents, K, F, 2, generator=g) + 0.1,
        "pi": torch.randn(num_agents, K, generator=g),
    }
    return batch, {k: v.requires_grad_() for k, v in outputs.items()}


def loop_loss(outputs, batch, endpoint: int = F - 1):
    """The spec's formulas written per agent, step and mode in float64; the mixture term at
    future step ``endpoint`` (the reference's: the last)."""
    pos = batch["agent__position"].double()
    head = batch["agent__heading"].double()
    mask = batch["agent__predict_mask"]
    out = {k: v.detach().double() for k, v in outputs.items()}
    num_agents = pos.shape[0]
    target = np.zeros((num_agents, F, 2))
    for a in range(num_agents):
        c, s = math.cos(head[a, T - 1]), math.sin(head[a, T - 1])
        for f in range(F):
            dx, dy = (pos[a, T + f, :2] - pos[a, T - 1, :2]).tolist()
            target[a, f] = (dx * c + dy * s, -dx * s + dy * c)

    def nll(loc, scale, y):
        return sum(math.log(2 * b) + abs(t - m) / b for m, b, t in zip(loc, scale, y, strict=True))

    best = []
    for a in range(num_agents):
        costs = [
            sum(float(np.hypot(*(out["loc_propose"][a, k, f].numpy() - target[a, f])))
                for f in range(F) if mask[a, T + f])
            for k in range(K)
        ]
        best.append(int(np.argmin(costs)))
    parts = {}
    for stage in ("propose", "refine"):
        per_step = []
        for f in range(F):
            vals = [
                nll(out[f"loc_{stage}"][a, best[a], f].tolist(),
                    out[f"scale_{stage}"][a, best[a], f].tolist(), target[a, f])
                for a in range(num_agents) if mask[a, T + f]
            ]
            per_step.append(sum(vals) / max(1, len(vals)))
        parts[f"reg_{stage}"] = sum(per_step) / F
    cls_terms = []
    for a in range(num_agents):
        if not mask[a, T + endpoint]:
            continue
        logits = out["pi"][a].tolist()
        log_norm = math.log(sum(math.exp(x) for x in logits))
        mix = sum(
            math.exp(logits[k] - log_norm)
            * math.exp(-nll(out["loc_refine"][a, k, endpoint].tolist(),
                            out["scale_refine"][a, k, endpoint].tolist(), target[a, endpoint]))
            for k in range(K)
        )
        cls_terms.append(-math.log(mix))
    parts["cls"] = sum(cls_terms) / max(1, len(cls_terms))
    parts["total"] = parts["reg_propose"] + parts["reg_refine"] + parts["cls"]
    return parts


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_loss_matches_loop(seed):
    batch, outputs = random_case(seed)
    loss = qcnet_loss(outputs, batch, CONFIG)
    expected = loop_loss(outputs, batch)
    assert set(loss) == {"total", "reg_propose", "reg_refine", "cls"}
    for key, value in expected.items():
        assert loss[key].dim() == 0
        assert loss[key].item() == pytest.approx(value, rel=1e-4, abs=1e-4), key


def test_streaming_windows_score_the_last_step_the_scenario_has():
    batch, outputs = random_case(5)
    # A window at the standard current step ends with the scenario: the reference's loss.
    standard = TOTAL_STEPS - 1 - F
    batch["agent__steps_left"] = torch.full((len(batch["agent__heading"]),),
                                            TOTAL_STEPS - 1 - standard)
    loss = qcnet_loss(outputs, batch, CONFIG)
    for key, value in loop_loss(outputs, batch).items():
        assert loss[key].item() == pytest.approx(value, rel=1e-4, abs=1e-4), key
    # Two steps later the window's last two future steps lie past the scenario.
    batch["agent__steps_left"] -= 2
    batch["agent__predict_mask"][:, -2:] = False  # as the window cutter leaves them
    loss = qcnet_loss(outputs, batch, CONFIG)
    expected = loop_loss(outputs, batch, endpoint=F - 3)
    assert expected["cls"] != 0.0
    for key, value in expected.items():
        assert loss[key].item() == pytest.approx(value, rel=1e-4, abs=1e-4), key
    # Without the steps left: the reference's last step, never observed here.
    del batch["agent__steps_left"]
    assert qcnet_loss(outputs, batch, CONFIG)["cls"].item() == 0.0


def test_classification_gradient_reaches_pi_only():
    batch, outputs = random_case(3)
    qcnet_loss(outputs, batch, CONFIG)["cls"].backward()
    assert outputs["pi"].grad is not None and outputs["pi"].grad.abs().sum() > 0
    for key in ("loc_propose", "scale_propose", "loc_refine", "scale_refine"):
        assert outputs[key].grad is None


def test_regression_uses_proposal_winner_for_both_stages():
    batch, outputs = random_case(4)
    loss = qcnet_loss(outputs, batch, CONFIG)
    (loss["reg_propose"] + loss["reg_refine"]).backward()
    grads = outputs["loc_refine"].grad.abs().sum(dim=(-1, -2))  # [A, K]
    assert torch.all((grads > 0).sum(-1) <= 1)  # at most the winner mode gets gradient
    assert torch.equal(grads > 0, outputs["loc_propose"].grad.abs().sum(dim=(-1, -2)) > 0)


def test_targets_are_in_agent_frame():
    pos = torch.zeros(1, T + F, 3)
    pos[0, T - 1, :2] = torch.tensor([10.0, 5.0])
    pos[0, T:, :2] = torch.tensor([10.0, 7.0])  # 2 m along +y in the city frame
    head = torch.full((1, T + F), math.pi / 2)  # facing +y
    target = agent_frame_targets({"agent__position": pos, "agent__heading": head}, T)
    torch.testing.assert_close(target[0, 0], torch.tensor([2.0, 0.0]), atol=1e-6, rtol=0)
