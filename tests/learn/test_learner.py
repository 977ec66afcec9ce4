"""The learner object: its checkpoint tensors in the layout RUN folders hold, a restored learner going on
alike, both target syncs, the divergence rule, and the stacked learner reading the same tensors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from backchannel.learn import LearnerConfig, TrainConfig
from backchannel.learn._learner import Learner, Update, network
from backchannel.learn._samplers import Batch
from backchannel.learn._stacked import StackedLearner

INPUTS, ACTIONS = 5, 3
MEAN, STD = np.linspace(-1, 1, INPUTS).astype(np.float32), np.linspace(0.5, 2, INPUTS).astype(np.float32)
CPU = torch.device("cpu")


def config(model: str = "mlp", learner: str = "double-dqn", **kw: object) -> TrainConfig:
    return TrainConfig(model=model, learner=LearnerConfig(kind=learner), lr=1e-2, **kw)  # type: ignore[arg-type]


def learner(c: TrainConfig, seed: int = 0) -> Learner:
    torch.manual_seed(seed)
    return Learner(c, INPUTS, ACTIONS, MEAN, STD, CPU)


def batch(seed: int, size: int = 16, recurrent: bool = False) -> Batch:
    g = torch.Generator().manual_seed(seed)
    shape = (size, 9) if recurrent else (size,)
    states = torch.randn((*shape[:1], shape[1] + 1 if recurrent else 2, INPUTS), generator=g)
    actions = torch.randint(ACTIONS, shape, generator=g)
    return Batch(states, actions, torch.randn(shape, generator=g), torch.ones(shape, dtype=torch.bool))


def by_hand(seed: int) -> tuple[dict[str, torch.Tensor], float]:
    """A checkpoint's tensors written as the RUN folder's layout says, from a network and a plain Adam."""
    torch.manual_seed(seed)
    net, target = network(config(), INPUTS, ACTIONS), network(config(), INPUTS, ACTIONS)
    for n in (net, target):
        n.set_normalization(torch.from_numpy(MEAN), torch.from_numpy(STD))
    opt = torch.optim.Adam(net.parameters(), lr=0.004)
    for _ in range(3):
        opt.zero_grad()
        net(torch.randn(8, INPUTS))[0].pow(2).mean().backward()
        opt.step()
    tensors = {f"online.{k}": v.detach().clone() for k, v in net.state_dict().items()}
    tensors |= {f"target.{k}": v.clone() for k, v in target.state_dict().items()}
    for i, p in enumerate(net.parameters()):
        st = opt.state[p]
        tensors |= {
            f"opt.{i}.step": st["step"],
            f"opt.{i}.exp_avg": st["exp_avg"],
            f"opt.{i}.exp_avg_sq": st["exp_avg_sq"],
        }
    tensors["torch_rng"] = torch.manual_seed(seed + 1).get_state()
    return tensors, 0.004


def assert_same_tensors(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert sorted(a) == sorted(b)
    for key in a:
        assert torch.equal(a[key].float(), b[key].float()), key


def test_the_checkpoint_layout_is_read_and_written_back() -> None:
    """Tensors laid out as a RUN's checkpoint holds them go into a learner, alone or in a stack, and come
    back out the same; the learner's Adam then holds the hand-made moments."""
    tensors, lr = by_hand(seed=3)
    alone = learner(config())
    alone.load_state_dict(tensors, lr)
    assert_same_tensors(alone.state_dict(), tensors)
    assert alone.lr == lr
    first = next(alone.net.parameters())
    assert torch.equal(alone.opt.state[first]["exp_avg"], tensors["opt.0.exp_avg"])
    nets = [network(config(), INPUTS, ACTIONS) for _ in range(4)]
    for n in nets:
        n.set_normalization(torch.from_numpy(MEAN), torch.from_numpy(STD))
    stack = StackedLearner([config(), config()], nets[:2], nets[2:], [torch.get_rng_state()] * 2, CPU)
    stack.load_state_dict(tensors, lr, run=1)
    assert_same_tensors(stack.state_dict(1), tensors)
    assert stack.lr == lr
    with pytest.raises(ValueError, match="expected the shape"):
        stack.load_state_dict(tensors | {"online.body.0.bias": torch.zeros(1)}, lr, run=0)


@pytest.mark.parametrize(
    ("model", "kind"), [("mlp", "dqn"), ("mlp", "bcq"), ("fc-lstm", "cql"), ("fc-lstm", "bcq"), ("supervised", "dqn")]
)
def test_a_restored_learner_goes_on_as_the_original(model: str, kind: str) -> None:
    c = config(model, kind)
    original = learner(c, seed=0)
    for step in range(4):
        original.update(batch(step, recurrent=c.recurrent))
        original.sync_target(step + 1)
    restored = learner(c, seed=1)  # other initial weights: all of them must come from the state
    restored.load_state_dict(original.state_dict(), original.lr)
    (a,), (b,) = (x.update(batch(9, recurrent=c.recurrent)) for x in (original, restored))
    assert a == b and np.isfinite(a.loss)
    assert_same_tensors(original.state_dict(), restored.state_dict())


def test_the_target_sync_hard_every_c_updates_or_polyak() -> None:
    hard = learner(config(target_update=3))
    before = {k: v.clone() for k, v in hard.target.state_dict().items()}
    hard.update(batch(0))
    for updates in (1, 2):
        hard.sync_target(updates)
        assert_same_tensors(hard.target.state_dict(), before)
    hard.sync_target(3, runs=())  # a run that stopped syncs no more
    assert_same_tensors(hard.target.state_dict(), before)
    hard.sync_target(3)
    assert_same_tensors(hard.target.state_dict(), hard.net.state_dict())
    soft = learner(config(polyak=0.25))
    target = {k: v.detach().numpy().copy() for k, v in soft.target.named_parameters()}
    soft.update(batch(0))
    online = {k: v.detach().numpy().copy() for k, v in soft.net.named_parameters()}
    soft.sync_target(1)
    for name, p in soft.target.named_parameters():
        np.testing.assert_allclose(p.detach().numpy(), 0.75 * target[name] + 0.25 * online[name], rtol=1e-6)


def test_divergence_is_a_non_finite_or_too_large_loss_or_q() -> None:
    assert not Update(-4.0, 4.9).diverged(5.0)
    assert Update(5.1, 0.0).diverged(5.0) and Update(0.0, -5.1).diverged(5.0)
    assert Update(float("nan"), 0.0).diverged(5.0) and Update(0.0, float("inf")).diverged(1e300)
