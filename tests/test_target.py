"""TargetActionSet: actions within r_a of the target policy, for modules and plain callables."""

import math

import pytest
import torch
from tensordict.nn import TensorDictModule

from torchrl_lcbt import TargetActionSet


def test_target_contains_uses_the_euclidean_or_infinity_norm():
    """contains() is l(a, pi(s)) <= r_a with l the L2 norm by default, L-inf as an option."""
    policy = lambda obs: torch.zeros(*obs.shape[:-1], 2)  # noqa: E731
    action = torch.tensor([[0.3, 0.3], [0.5, 0.0], [0.51, 0.0]])
    obs = torch.zeros(3, 1)
    assert TargetActionSet(policy, 0.5).contains(obs, action).tolist() == [True, True, False]
    assert TargetActionSet(policy, 0.4, norm="inf").contains(obs, action).tolist() == [
        True,
        False,
        False,
    ]


def test_target_accepts_a_tensordict_module():
    """A TensorDictModule reading 'observation' and writing 'action' serves as target policy."""
    module = TensorDictModule(torch.nn.Linear(1, 1, bias=False), ["observation"], ["action"])
    with torch.no_grad():
        module.module.weight.fill_(2.0)
    targets = TargetActionSet(module, radius=0.1)
    assert targets.target(torch.tensor([[0.25]])).tolist() == [[0.5]]
    assert targets.contains(torch.tensor([[0.25]]), torch.tensor([[0.55]])).tolist() == [True]


def test_target_rejects_bad_input():
    """radius <= 0, an unknown norm and a policy of the wrong output shape raise clearly."""
    with pytest.raises(ValueError, match="radius must be > 0, got -1.0"):
        TargetActionSet(lambda obs: obs, -1.0)
    with pytest.raises(ValueError, match="norm must be 2 or inf, got 1"):
        TargetActionSet(lambda obs: obs, 1.0, norm=1)
    targets = TargetActionSet(lambda obs: obs, 1.0)
    with pytest.raises(ValueError, match="shape \\(2, 3\\), expected the action shape \\(2, 1\\)"):
        targets.contains(torch.zeros(2, 3), torch.zeros(2, 1))
    with pytest.raises(ValueError, match="target action contains NaN"):
        targets.contains(torch.tensor([[math.nan]]), torch.zeros(1, 1))


class _Doubling(TensorDictModule):
    """A TensorDictModule subclass: not called directly (it may override forward)."""


def test_target_plain_tensordict_module_gives_the_module_output():
    """A plain TensorDictModule is called through its module, with the same actions as the TD path."""
    torch.manual_seed(0)
    linear = torch.nn.Linear(3, 2)
    obs, action = torch.randn(7, 3), torch.randn(7, 2)
    plain = TargetActionSet(TensorDictModule(linear, ["observation"], ["action"]), radius=0.8)
    subclass = TargetActionSet(_Doubling(linear, ["observation"], ["action"]), radius=0.8)
    other_keys = TargetActionSet(TensorDictModule(linear, ["obs"], ["act"]), radius=0.8)
    callable_ = TargetActionSet(linear, radius=0.8)
    assert plain._direct is linear and subclass._direct is None and other_keys._direct is None
    hooked = TensorDictModule(linear, ["observation"], ["action"])
    hooked.register_forward_hook(lambda module, args, out: out)
    assert TargetActionSet(hooked, radius=0.8)._direct is None
    with torch.no_grad():
        expected = linear(obs)
    for targets in (plain, subclass, callable_):
        assert torch.equal(targets.target(obs), expected)
        assert torch.equal(targets.contains(obs, action), plain.contains(obs, action))
    other_keys.observation_key, other_keys.action_key = "obs", "act"
    other_keys.policy = other_keys.policy  # re-derives the direct call for the new keys
    assert other_keys._direct is linear


@pytest.mark.parametrize("norm", [2, "inf"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_target_one_state_paths_decide_as_contains(norm, dtype):
    """_contains_one (tensor target, or forward_one on floats) decides as contains, also at r_a.

    Actions are drawn around the target, including exactly ``target +- radius`` and the values one
    ulp either side, where a distance computed in another precision would decide differently.
    """
    from torchrl_lcbt.envs import SliderTargetPolicy, as_policy

    generator = torch.Generator().manual_seed(1)
    targets = {
        "forward_one": TargetActionSet(as_policy(SliderTargetPolicy()), radius=0.1, norm=norm),
        "tensor": TargetActionSet(lambda obs: SliderTargetPolicy()(obs), radius=0.1, norm=norm),
    }
    assert (
        targets["forward_one"]._forward_one is not None and targets["tensor"]._forward_one is None
    )
    reference = targets["tensor"]
    for _ in range(800):
        obs = (torch.rand(1, 1, generator=generator, dtype=torch.float64) * 2 - 1).to(dtype)
        center = reference.target(obs)
        offset = torch.tensor(
            [[0.1, -0.1, 0.05, 0.3][int(torch.randint(4, (1,), generator=generator))]]
        )
        action = (center + offset.to(dtype)).to(dtype)
        for candidate in (
            action,
            torch.nextafter(action, action + 1),
            torch.nextafter(action, action - 1),
        ):
            expected = bool(reference.contains(obs, candidate))
            for target in targets.values():
                assert target._contains_one(obs, candidate, obs.reshape(-1).tolist()) == expected
                assert target._contains_one(obs, candidate) == expected


def test_target_one_state_path_keeps_module_hooks():
    """A forward hook on the target module is still called: no shortcut past Module.__call__."""
    from torchrl_lcbt.envs import SliderTargetPolicy, as_policy

    policy = as_policy(SliderTargetPolicy())
    target = TargetActionSet(policy, radius=0.1)
    calls = []
    handle = policy.module.register_forward_hook(lambda module, args, out: calls.append(out))
    obs, action = torch.tensor([[0.2]]), torch.tensor([[-0.45]])
    assert target._contains_one(obs, action, [0.2]) is True
    assert len(calls) == 1
    handle.remove()
    assert target._contains_one(obs, action, [0.2]) is True
    assert len(calls) == 1  # without the hook: forward_one, no module call


def test_target_policy_hooks_run():
    """A forward hook on the target module, or a global one, runs when the target set calls it
    (the direct call is taken only when nothing hooks the module), and the target module's own
    verdicts are not used then (the hook would not see them)."""
    from torch.nn.modules.module import register_module_forward_hook
    from torchrl_lcbt.envs import VehicleTargetPolicy

    policy = VehicleTargetPolicy()
    targets = TargetActionSet(policy, radius=0.5)
    obs, action = torch.full((4, 5), 7.0), torch.zeros(4, 5)
    pytest.importorskip("numba")
    assert targets._clear_verdicts(obs, action) is not None
    seen = []
    for register in (policy.register_forward_hook, register_module_forward_hook):
        handle = register(lambda module, args, output: seen.append(type(module).__name__))
        try:
            targets.target(obs)
            assert seen == ["VehicleTargetPolicy"]
            assert targets._clear_verdicts(obs, action) is None
        finally:
            handle.remove()
        seen.clear()
    assert targets._clear_verdicts(obs, action) is not None
