"""bidex_common.training: the loop both trainers share."""

import json

import pytest
import torch

from bidex_common.training import TrainingState, run_training


def _setup(tmp_path, losses=None):
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    x, y = torch.randn(32, 3), torch.randn(32, 1)
    saves: list[int] = []
    state = TrainingState()

    def loss_at(step):
        if losses is not None and step in losses:
            return torch.tensor(losses[step], requires_grad=True), {"part": 0.0}
        loss = ((model(x) - y) ** 2).mean()
        return loss, {"part": 2.0 * step}

    kwargs = dict(total_steps=10, lr_at=lambda k: 0.1 / (1 + k), loss_at=loss_at,
                  save=lambda: saves.append(state.step), checkpoint=tmp_path / "last.pt",
                  log_path=tmp_path / "log.jsonl", log_every=4, checkpoint_every=5,
                  progress=False)  # fmt: skip
    return model, opt, state, saves, kwargs


def test_logs_checkpoints_and_lr_follow_the_cadence(tmp_path):
    model, opt, state, saves, kw = _setup(tmp_path)
    run_training(model, opt, state, **kw)
    assert state.step == 10 and saves == [5, 10] and state.saved_step == 10
    log = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [e["step"] for e in log] == [4, 8, 10] == [e["step"] for e in state.history]
    assert log[0]["part"] == pytest.approx(2.0 * (0 + 1 + 2 + 3) / 4)  # the window's mean
    assert log[-1]["lr"] == pytest.approx(0.1 / 10) and opt.param_groups[0]["lr"] == log[-1]["lr"]
    assert log[-1]["loss"] < log[0]["loss"]  # it learns


def test_stop_after_checkpoints_where_it_stops_and_resumes_from_there(tmp_path):
    model, opt, state, saves, kw = _setup(tmp_path)
    run_training(model, opt, state, stop_after=3, **kw)
    assert state.step == 3 and saves == [3]
    run_training(model, opt, state, **kw)
    assert state.step == 10 and saves == [3, 5, 10]


def test_a_loss_that_is_not_finite_stops_before_the_update(tmp_path):
    model, opt, state, saves, kw = _setup(tmp_path, losses={6: float("nan")})
    with pytest.raises(FloatingPointError, match=r"loss is nan at step 6 .*last.pt holds step 5"):
        run_training(model, opt, state, **kw)
    assert state.step == 6 and saves == [5]  # step 6 was never applied
