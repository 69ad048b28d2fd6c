"""The synergy reward's math (learner/synergy.py), the forward models (learner/forward_models.py) and the TD clip
range, without simulators: a TwoArmLift-shaped observation layout stands in for the environment."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from common.config import ConfigError, LearnerConfig, resolve
from learner.ddpg import DDPG, td_target
from learner.forward_models import (
    FitConfig,
    ForwardModel,
    Transitions,
    episode_transitions,
    field_indices,
    fit_forward_model,
    heldout_errors,
    load_estimators,
    model_layout,
    save_estimators,
    split_episodes,
)
from learner.synergy import (
    SynergyReward,
    annealed_weight,
    compose,
    ema_update,
    mix_rewards,
    r_int_joint,
    r_int_true_next,
    return_bounds,
    reward_range,
    scale_bonus,
)
from tests.synergy_fixtures import ACT_DIM, ACTION_SLICES, ENV, LAYOUT, OBS_DIM, arm_model, joint_model

POT = field_indices(LAYOUT, ["pot/pos", "pot/rot6"])


def batch(n: int = 32, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS_DIM, generator=g)
    act = torch.rand(n, ACT_DIM, generator=g) * 2 - 1
    nxt = obs + 0.01 * torch.randn(n, OBS_DIM, generator=g)
    return obs, act, nxt


# ------------------------------------------------------------------------------------------------------ layout
def test_model_layout_reads_the_object_its_arms_and_their_action_slices():
    lay0, lay1, both = (model_layout(LAYOUT, ACTION_SLICES, arms) for arms in ((0,), (1,), (0, 1)))
    assert list(lay0.target_index) == POT and lay0.target_index == lay1.target_index == both.target_index
    assert lay0.act_index == (0, 1, 2, 3) and lay1.act_index == (4, 5, 6, 7) and both.act_index == tuple(range(8))
    assert "arm0/eef_pos" in lay0.obs_fields and not any(f.startswith("arm1/") for f in lay0.obs_fields)
    assert not any(f.startswith("arm0/") for f in lay1.obs_fields)
    assert set(lay0.obs_fields) | set(lay1.obs_fields) == set(both.obs_fields)
    assert lay0.obs_fields[:4] == ("pot/pos", "pot/rot6", "pot/linvel", "pot/angvel")
    with pytest.raises(ValueError, match="layout: .*'cube/pos'"):
        model_layout(LAYOUT, ACTION_SLICES, (0,), object_fields=("cube/pos",))


def _rot6(rot: np.ndarray) -> np.ndarray:
    return rot[:, :2].ravel()  # row-major 3x2, as the observation stores it


def test_constant_velocity_prior_coasts_the_pose():
    from learner.forward_models import constant_velocity_change

    lay = model_layout(LAYOUT, ACTION_SLICES, (0,), prior_dt=0.05)
    assert lay.prior_dt == 0.05 and lay.pos_slot == (0, 1, 2) and lay.rot6_slot == tuple(range(3, 9))
    assert lay.linvel_index == tuple(range(89, 92)) and lay.angvel_index == tuple(range(92, 95))
    yaw, w, v, dt = 0.3, np.array([0.0, 0.0, 2.0]), np.array([0.1, -0.2, 0.05]), 1e-3
    rz = lambda a: np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])  # noqa: E731
    obj = torch.tensor(np.concatenate([[1.0, 2.0, 3.0], _rot6(rz(yaw))]))[None]
    got = constant_velocity_change(obj, torch.tensor(v)[None], torch.tensor(w)[None], dt,
                                   torch.tensor(lay.pos_slot), torch.tensor(lay.rot6_slot))[0].numpy()
    np.testing.assert_allclose(got[:3], v * dt)
    np.testing.assert_allclose(got[3:], _rot6(rz(yaw + 2.0 * dt)) - _rot6(rz(yaw)), atol=1e-5)  # turning about z
    # a fitted model with a zero MLP output predicts the coasting pose
    model = ForwardModel(lay)
    model.zero_output()
    obs, act, _ = batch(4)
    with torch.no_grad():
        expected = obs[:, POT] + constant_velocity_change(obs[:, POT], obs[:, 89:92], obs[:, 92:95], 0.05,
                                                          model.pos_slot, model.rot6_slot)
        torch.testing.assert_close(model(obs, act), expected)
    with pytest.raises(ValueError, match="prior_dt"):
        model_layout(LAYOUT, ACTION_SLICES, (0,), object_fields=("pot/pos", "pot/linvel"), prior_dt=0.05)


def test_prediction_losses_hand_checked():
    from learner.forward_models import prediction_loss

    out, target = torch.tensor([[3.0, 0.0], [0.0, 0.0]]), torch.tensor([[0.0, 4.0], [0.0, 0.0]])
    assert float(prediction_loss(out, target, "l2")) == pytest.approx(2.5, abs=1e-5)  # (5 + 0) / 2
    assert float(prediction_loss(out, target, "mse")) == pytest.approx(25 / 4)
    with pytest.raises(ValueError, match="^loss: "):
        prediction_loss(out, target, "l1")


# ------------------------------------------------------------------------------------------------------ compose
def _linear(model: ForwardModel, weight: torch.Tensor) -> None:
    """Make the model's MLP one linear map x -> weight @ x (identity normalisers)."""
    lin = nn.Linear(weight.shape[1], weight.shape[0], bias=False)
    with torch.no_grad():
        lin.weight.copy_(weight)
    model.net = nn.Sequential(lin)


class _ScaledByAction(nn.Module):
    """x -> x[:, col] * x[:, :n_out]: a change of the object state proportional to it, scaled by one input (an
    action entry): a model whose action's effect depends on the state it acts on."""

    def __init__(self, col: int, n_out: int) -> None:
        super().__init__()
        self.col, self.n_out = col, n_out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, self.col : self.col + 1] * x[:, : self.n_out]


def test_compose_applies_f_a_then_b_s_action_effect_on_the_state_a_leaves():
    """f_composed = f_A(s, a_A) + f_B(s_A, a_B) - f_B(s_A, 0): A's step, then the change B's action makes to A's
    predicted state; the order matters, and each model reads its own action slice."""
    f_a, f_b = arm_model(0), arm_model(1)
    n_in, n_out = f_a.in_dim, f_a.out_dim
    # f_A: the object moves by arm 0's first action entry (every entry); f_B: the object state grows by arm 1's
    # first action entry times itself (its effect depends on where A left the object).
    wa = torch.zeros(n_out, n_in)
    wa[:, len(f_a.layout.obs_index)] = 1.0
    _linear(f_a, wa)
    f_b.net = nn.Sequential(_ScaledByAction(len(f_b.layout.obs_index), n_out))  # the object state comes first in x
    obs, act, _ = batch(8)
    obs[:, POT] = obs[:, POT].clamp(-4, 4)  # inside the input clip
    s = obs[:, POT]
    with torch.no_grad():
        got = compose(f_a, f_b, obs, act)
        mid = s + act[:, :1]
        torch.testing.assert_close(got, mid + act[:, 4:5] * mid)  # A, then B's effect on A's result
        assert not torch.allclose(compose(f_b, f_a, obs, act), got)  # B first: (s + a_B s) + a_A


def test_composition_predicts_one_step_of_drift_for_a_moving_pot_that_no_arm_touches():
    """Models with the constant-velocity prior and no learned change (a pot coasting, arms acting elsewhere): each
    single-arm model predicts s + v dt, and so does the composition; chaining the models' whole steps, f_B(s_A, a_B),
    would predict two steps of drift (s + 2 v dt), paying r_int = ||v dt|| for motion no arm caused."""
    dt = 0.05
    f_a, f_b = (ForwardModel(model_layout(LAYOUT, ACTION_SLICES, (arm,), prior_dt=dt)) for arm in (0, 1))
    for m in (f_a, f_b):
        m.zero_output()
    obs, act, _ = batch(16, seed=3)
    layout = {name: slice(start, stop) for name, start, stop in LAYOUT}
    obs[:, layout["pot/angvel"]] = 0.0  # a sliding pot: position drift only
    v = obs[:, layout["pot/linvel"]]
    pos = layout["pot/pos"]
    with torch.no_grad():
        one_step = obs[:, POT].clone()
        one_step[:, : pos.stop - pos.start] += v * dt
        torch.testing.assert_close(f_a(obs, act), one_step)
        torch.testing.assert_close(compose(f_a, f_b, obs, act), one_step)
        chained = f_b(obs.index_copy(-1, f_a.target_index, f_a(obs, act)), act)
        torch.testing.assert_close(r_int_joint(chained, compose(f_a, f_b, obs, act)),
                                   torch.linalg.vector_norm(v * dt, dim=-1))


def test_each_model_ignores_the_other_arms_action_and_the_composition_sees_both():
    f_a, f_b = arm_model(0, 1), arm_model(1, 2)
    for m in (f_a, f_b):
        with torch.no_grad():
            m.delta_std.fill_(0.1)
    obs, act, _ = batch(16)
    other = act.clone()
    other[:, 4:] = torch.rand(16, 4) * 2 - 1  # arm 1's slice changes
    mine = act.clone()
    mine[:, :4] = torch.rand(16, 4) * 2 - 1  # arm 0's slice changes
    with torch.no_grad():
        torch.testing.assert_close(f_a(obs, other), f_a(obs, act))
        torch.testing.assert_close(f_b(obs, mine), f_b(obs, act))
        assert not torch.allclose(f_a(obs, mine), f_a(obs, act))
        base = compose(f_a, f_b, obs, act)
        assert not torch.allclose(compose(f_a, f_b, obs, other), base)
        assert not torch.allclose(compose(f_a, f_b, obs, mine), base)
        # by hand: A's prediction written into s, then B's action's effect there (B holding still as the base)
        mid = obs.clone()
        mid[:, POT] = f_a(obs, act)
        idle = act.clone()
        idle[:, 4:] = 0.0
        torch.testing.assert_close(base, f_a(obs, act) + f_b(mid, act) - f_b(mid, idle))


# ------------------------------------------------------------------------------------------------------ r_int
def test_r_int_is_zero_for_equal_predictions_and_grows_with_their_difference():
    x = torch.randn(10, 9)
    d = torch.randn(10, 9)
    torch.testing.assert_close(r_int_joint(x, x), torch.zeros(10))
    sizes = [r_int_joint(x + t * d, x) for t in (0.5, 1.0, 2.0)]
    torch.testing.assert_close(sizes[1], torch.linalg.vector_norm(d, dim=-1))
    assert torch.all(sizes[0] < sizes[1]) and torch.all(sizes[1] < sizes[2])
    torch.testing.assert_close(r_int_true_next(x, x + d), torch.linalg.vector_norm(d, dim=-1))


def test_bonus_is_zero_when_f_joint_equals_the_composition():
    syn = SynergyReward(arm_model(0), arm_model(1, 1), joint_model(), normalize=False, clip=0.0)
    obs, act, nxt = batch(12)
    exact = lambda o, a: compose(syn.f_a, syn.f_b, o, a)  # noqa: E731
    syn.f_joint.forward = exact
    torch.testing.assert_close(syn.bonus(obs, act, nxt), torch.zeros(12))
    shift = torch.randn(9)
    for t, expected in ((0.1, 0.1), (1.0, 1.0)):
        syn.f_joint.forward = lambda o, a, t=t: exact(o, a) + t * shift
        torch.testing.assert_close(syn.bonus(obs, act, nxt), torch.full((12,), expected * float(shift.norm())))


def test_update_takes_r_int_from_f_joint_before_its_step_on_the_batch():
    import copy

    syn = SynergyReward(arm_model(0), arm_model(1, 1), joint_model(), normalize=False, clip=0.0)
    for s in range(3):
        syn.update(*batch(32, seed=s))
    before = copy.deepcopy(syn.f_joint)
    obs, act, nxt = batch(32, seed=7)
    step = syn.update(obs, act, nxt)
    fj = syn.f_joint
    before.set_normalizers(fj.in_mean, fj.in_std, fj.delta_mean, fj.delta_std)  # they take in the batch first
    with torch.no_grad():
        expected = r_int_joint(before(obs, act), compose(syn.f_a, syn.f_b, obs, act))
        torch.testing.assert_close(step.r_int, expected)
        assert not torch.allclose(syn.bonus(obs, act, nxt), expected)  # f_joint has moved since


def test_true_next_bonus_is_the_composed_models_error():
    syn = SynergyReward(arm_model(0), arm_model(1, 1), None, reward="true-next", normalize=False, clip=0.0)
    assert syn.f_joint is None and np.isnan(syn.train_joint(*batch(4)))
    obs, act, nxt = batch(6)
    with torch.no_grad():
        expected = torch.linalg.vector_norm(compose(syn.f_a, syn.f_b, obs, act) - nxt[:, POT], dim=-1)
    torch.testing.assert_close(syn.bonus(obs, act, nxt), expected)
    with pytest.raises(ValueError, match="synergy_gradient"):
        syn.actor_term(obs, act)


@pytest.mark.parametrize("reward", ["constant", "shuffled", "surprise"])
def test_the_controls_train_f_joint_and_pay_a_bonus_without_compositional_information(reward):
    """constant: every transition gets the batch mean of joint's bonus; shuffled: joint's bonuses permuted within
    the batch; surprise: r_int is f_joint's own error against the true next object state. Each trains f_joint as
    joint does, and none has the analytic gradient."""
    import copy

    make = lambda kind: SynergyReward(arm_model(0), arm_model(1, 1), joint_model(), reward=kind, normalize=False,  # noqa: E731
                                      clip=0.0, seed=5)
    syn, joint = make(reward), make("joint")
    for m in (syn, joint):  # a non-trivial f_joint, identical in both
        with torch.no_grad():
            m.f_joint.delta_std.fill_(0.3)
    obs, act, nxt = batch(64, seed=4)
    before = copy.deepcopy(syn.f_joint)
    step, ref = syn.update(obs, act, nxt), joint.update(obs, act, nxt)
    fj = syn.f_joint
    before.set_normalizers(fj.in_mean, fj.in_std, fj.delta_mean, fj.delta_std)  # they take in the batch first
    assert np.isfinite(step.joint_loss) and step.joint_loss == pytest.approx(ref.joint_loss)
    assert any(not torch.equal(p, q) for p, q in zip(before.parameters(), fj.parameters(), strict=True))  # stepped
    if reward == "constant":
        torch.testing.assert_close(step.r_int, ref.r_int)
        torch.testing.assert_close(step.bonus, torch.full_like(ref.bonus, float(ref.bonus.mean())))
    elif reward == "shuffled":
        torch.testing.assert_close(step.r_int, ref.r_int)
        assert not torch.equal(step.bonus, ref.bonus)
        torch.testing.assert_close(step.bonus.sort().values, ref.bonus.sort().values)
    else:
        with torch.no_grad():
            expected = torch.linalg.vector_norm(before(obs, act) - nxt[:, POT], dim=-1)
        torch.testing.assert_close(step.r_int, expected)
        assert not torch.allclose(step.r_int, ref.r_int)
    with pytest.raises(ValueError, match="synergy_gradient"):
        syn.actor_term(obs, act)


def test_the_shuffled_control_is_seeded_and_resumes_its_permutations():
    a = SynergyReward(arm_model(0), arm_model(1, 1), joint_model(), reward="shuffled", seed=3)
    b = SynergyReward(arm_model(0), arm_model(1, 1), joint_model(), reward="shuffled", seed=3)
    a.update(*batch(32, seed=1))
    b.load_state_dict(a.state_dict())
    torch.testing.assert_close(a.update(*batch(32, seed=2)).bonus, b.update(*batch(32, seed=2)).bonus)


def test_running_scale_and_clip():
    avg, w = ema_update(0.0, 0.0, 4.0, decay=0.9)
    assert avg / w == pytest.approx(4.0)  # bias-corrected: the first value is the estimate
    avg, w = ema_update(avg, w, 2.0, decay=0.9)
    assert 2.0 < avg / w < 4.0
    r = torch.tensor([0.0, 1.0, 2.0, 30.0])
    torch.testing.assert_close(scale_bonus(r, 2.0, 5.0), torch.tensor([0.0, 0.5, 1.0, 5.0]))
    torch.testing.assert_close(scale_bonus(r, 2.0, 0.0), torch.tensor([0.0, 0.5, 1.0, 15.0]))
    torch.testing.assert_close(mix_rewards(torch.tensor([-1.0, 0.0]), torch.tensor([2.0, 1.0]), 0.1), torch.tensor([-0.8, 0.1]))
    syn = SynergyReward(arm_model(0), arm_model(1), joint_model(), normalize=True, clip=5.0)
    assert syn.scale == 1.0
    b = syn.scaled(torch.full((8,), 0.004))  # a tiny raw scale normalises to about 1
    torch.testing.assert_close(b, torch.ones(8))
    assert syn.scale == pytest.approx(0.004)


# ------------------------------------------------------------------------------------------------------ clip range
def test_td_clip_range_follows_the_reward_range():
    gamma = 0.98
    assert reward_range() == (-1.0, 0.0) and reward_range(0.0, 5.0) == (-1.0, 0.0)
    assert return_bounds(*reward_range(), gamma) == pytest.approx((-50.0, 0.0))
    assert reward_range(0.1, 5.0) == pytest.approx((-1.0, 0.5))
    assert return_bounds(*reward_range(0.1, 5.0), gamma) == pytest.approx((-50.0, 25.0))
    assert reward_range(0.1, 0.0) == (-1.0, float("inf"))  # no clip: unbounded above
    # without synergy the DDPG agent clips exactly as before
    plain = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=8, layers=1, gamma=gamma), torch.device("cpu"))
    assert plain.clip_return == pytest.approx((-50.0, 0.0))
    r, q_next = torch.tensor([0.5, 0.5, -1.0]), torch.tensor([30.0, 10.0, -60.0])
    torch.testing.assert_close(td_target(r, q_next, gamma, plain.clip_return), torch.tensor([0.0, 0.0, -50.0]))
    # with a bonus in [0, 0.5] the positive returns it brings survive up to 25
    bonus = DDPG(4, 3, 2, 1.0, LearnerConfig(hidden=8, layers=1, gamma=gamma), torch.device("cpu"), reward_range=(-1.0, 0.5))
    assert bonus.clip_return == pytest.approx((-50.0, 25.0))
    torch.testing.assert_close(td_target(r, q_next, gamma, bonus.clip_return), torch.tensor([25.0, 10.3, -50.0]))
    torch.testing.assert_close(
        td_target(r, q_next, gamma, (-50.0, float("inf"))), torch.tensor([29.9, 10.3, -50.0])
    )


# ------------------------------------------------------------------------------------------------------ gradients
def test_no_gradient_reaches_the_frozen_models_the_critic_target_or_f_joint_from_the_actor():
    torch.manual_seed(0)
    goal_dim = 6
    agent = DDPG(OBS_DIM, goal_dim, ACT_DIM, 1.0, LearnerConfig(hidden=16, layers=2), torch.device("cpu"),
                 reward_range=(-1.0, 0.5))
    syn = SynergyReward(arm_model(0), arm_model(1, 1), joint_model(), weight=0.1)
    frozen = [p.clone() for p in [*syn.f_a.parameters(), *syn.f_b.parameters()]]
    target = [p.clone() for p in agent.critic_target.parameters()]
    joint_before = [p.clone() for p in syn.f_joint.parameters()]
    actor_before = [p.clone() for p in agent.actor.parameters()]
    obs, act, nxt = batch(64)
    og, nog = torch.randn(64, OBS_DIM + goal_dim), torch.randn(64, OBS_DIM + goal_dim)
    step = syn.update(obs, act, nxt)
    assert not step.r_int.requires_grad and not step.bonus.requires_grad and np.isfinite(step.joint_loss)
    rew = mix_rewards(-torch.ones(64), step.bonus, syn.weight)
    assert not rew.requires_grad
    assert any(not torch.equal(a, b) for a, b in zip(joint_before, syn.f_joint.parameters(), strict=True))
    for p in syn.f_joint.parameters():
        p.grad = None
    agent.update(og, act, rew, nog, actor_bonus=lambda pi: syn.weight * syn.actor_term(obs, pi))
    for m in (syn.f_a, syn.f_b):
        assert all(p.grad is None and not p.requires_grad for p in m.parameters())
    assert all(torch.equal(a, b) for a, b in zip(frozen, [*syn.f_a.parameters(), *syn.f_b.parameters()], strict=True))
    assert all(p.grad is None for p in syn.f_joint.parameters())  # the actor term did not train f_joint
    assert all(p.requires_grad for p in syn.f_joint.parameters())  # and left it trainable
    assert all(p.grad is None for p in agent.critic_target.parameters())
    assert all(torch.equal(a, b) for a, b in zip(target, agent.critic_target.parameters(), strict=True))
    assert any(not torch.equal(a, b) for a, b in zip(actor_before, agent.actor.parameters(), strict=True))


def test_the_analytic_actor_term_has_a_finite_nonzero_gradient_in_the_action():
    syn = SynergyReward(arm_model(0), arm_model(1, 1), joint_model(), weight=0.1)
    syn.update(*batch(64, seed=1))  # f_joint differs from the composition now
    obs, act, _ = batch(16, seed=2)
    pi = act.clone().requires_grad_(True)
    syn.actor_term(obs, pi).sum().backward()
    assert torch.isfinite(pi.grad).all() and pi.grad.abs().sum() > 0


# ------------------------------------------------------------------------------------------------------ fitting, file
def _synthetic_episodes(n: int, t: int, arm: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The pot moves by 0.01 x the acting arm's first three action entries; everything else is noise."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, t + 1, OBS_DIM)).astype(np.float32)
    act = np.zeros((n, t, ACT_DIM), np.float32)
    sl = slice(*ACTION_SLICES[arm])
    act[:, :, sl] = rng.uniform(-1, 1, size=(n, t, 4))
    pos = slice(80, 83)
    for k in range(t):
        obs[:, k + 1, POT] = obs[:, k, POT]  # the pot's pose persists; its rotation never changes
        obs[:, k + 1, pos] += 0.01 * act[:, k, sl.start:sl.start + 3]
    return obs, act


def test_fitting_beats_the_no_change_predictor_on_a_learnable_motion():
    obs, act = _synthetic_episodes(20, 25, arm=0, seed=0)
    train_idx, val_idx = split_episodes(20, 0.25, seed=0)
    assert len(val_idx) == 5 and not set(train_idx) & set(val_idx)
    model = arm_model(0)
    res = fit_forward_model(model, episode_transitions(obs[train_idx], act[train_idx]),
                            episode_transitions(obs[val_idx], act[val_idx]), FitConfig(epochs=30, batch_size=32))
    assert res.model_error < 0.5 * res.baseline_error, res
    assert res.by_field["pot/pos"]["model_error"] < 0.5 * res.by_field["pot/pos"]["baseline_error"]
    assert res.epochs == 30 and len(res.val_loss) == 30


def test_early_stopping_keeps_the_best_epoch():
    obs, act = _synthetic_episodes(6, 10, arm=1, seed=1)
    train, held = episode_transitions(obs[:4], act[:4]), episode_transitions(obs[4:], act[4:])
    model = arm_model(1)
    res = fit_forward_model(model, train, held, FitConfig(epochs=200, patience=3, lr=3e-3))
    assert res.epochs < 200 and res.epochs - res.best_epoch == 3
    kept = heldout_errors(model, held)
    assert kept["model_error"] == pytest.approx(res.model_error)


def test_estimator_file_round_trip_with_weights_only(tmp_path):
    models = {"arm0": arm_model(0), "arm1": arm_model(1, 1)}
    with torch.no_grad():
        models["arm0"].in_mean.fill_(0.3)
        models["arm1"].delta_std.fill_(0.02)
    path = save_estimators(tmp_path / "est.pt", models, ENV, OBS_DIM, ACT_DIM, LAYOUT, ACTION_SLICES, {"note": "x"})
    torch.load(path, weights_only=True)  # a plain dict of tensors, lists and numbers
    est = load_estimators(path)
    assert est.env == ENV and (est.obs_dim, est.act_dim) == (OBS_DIM, ACT_DIM) and est.metadata == {"note": "x"}
    assert est.layout == LAYOUT and est.action_slices == ACTION_SLICES
    obs, act, _ = batch(5)
    for name, m in models.items():
        loaded = est.models[name]
        assert loaded.layout == m.layout and not any(p.requires_grad for p in loaded.parameters())
        with torch.no_grad():
            torch.testing.assert_close(loaded(obs, act), m(obs, act))
    with pytest.raises(FileNotFoundError, match="synergy"):
        load_estimators(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a file")
    with pytest.raises(ValueError, match="synergy"):
        load_estimators(tmp_path / "junk.pt")


def test_loading_refuses_a_file_of_another_env_or_size(tmp_path):
    models = {"arm0": arm_model(0), "arm1": arm_model(1)}
    path = save_estimators(tmp_path / "est.pt", models, ENV, OBS_DIM, ACT_DIM, LAYOUT, ACTION_SLICES)
    syn = SynergyReward.from_file(path, ENV, OBS_DIM, ACT_DIM)
    assert syn.f_joint is not None and syn.f_joint.layout.act_index == tuple(range(8))
    with torch.no_grad():  # f_joint starts as 'the mean change': its output layer is zero
        assert torch.count_nonzero(syn.f_joint.net[-1].weight) == 0
    with pytest.raises(ConfigError, match="^synergy: .*robosuite:TwoArmLift.*robosuite:TwoArmOther"):
        SynergyReward.from_file(path, "robosuite:TwoArmOther", OBS_DIM, ACT_DIM)
    with pytest.raises(ConfigError, match="^synergy: .*101/8.*99/8"):
        SynergyReward.from_file(path, ENV, 99, ACT_DIM)
    with pytest.raises(ConfigError, match="^synergy: "):
        SynergyReward.from_file(tmp_path / "none.pt", ENV, OBS_DIM, ACT_DIM)


def test_synergy_state_dict_round_trip():
    a = SynergyReward(arm_model(0), arm_model(1), joint_model(3))
    for s in range(3):
        a.update(*batch(32, seed=s))
    b = SynergyReward(arm_model(0), arm_model(1), joint_model(4))
    b.load_state_dict(a.state_dict())
    obs, act, nxt = batch(8, seed=9)
    torch.testing.assert_close(a.bonus(obs, act, nxt), b.bonus(obs, act, nxt))
    assert a.scale == b.scale and a.in_moments.count == b.in_moments.count == 96
    assert a.update(obs, act, nxt).joint_loss == pytest.approx(b.update(obs, act, nxt).joint_loss)


# ------------------------------------------------------------------------------------------------------ config
def test_config_refuses_synergy_without_two_arms():
    base = {"env": {"env": "FetchReach-v4"}, "learner": {"synergy": "est.pt"}}
    with pytest.raises(ConfigError, match=r"^synergy: .*two-arm.*FetchReach-v4"):
        resolve(["run", "env", "learner"], None, base)
    ok = resolve(["run", "env", "learner"], None, {"env": {"env": ENV}, "learner": {"synergy": "est.pt"}})
    assert ok["learner"].synergy_reward == "joint" and ok["learner"].synergy_weight == 0.1
    resolve(["run", "env", "learner"], None, {"env": {"env": "FetchReach-v4"}})  # off: any env
    for bad, field in (({"synergy_reward": "both"}, "synergy_reward"), ({"synergy_weight": -1.0}, "synergy_weight"),
                       ({"synergy_clip": -1.0}, "synergy_clip"),
                       ({"synergy": "e.pt", "synergy_reward": "true-next", "synergy_gradient": True}, "synergy_gradient")):
        with pytest.raises(ConfigError, match=f"^{field}: "):
            resolve(["run", "env", "learner"], None, {"env": {"env": ENV}, "learner": bad})


def test_coop_train_with_synergy_on_fetch_exits_with_a_clear_message(capsys):
    from coop.cli import main

    with pytest.raises(SystemExit) as e:
        main(["train", "--env", "FetchReach-v4", "--synergy", "est.pt", "--synergy-weight", "0.2"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "synergy: the synergy reward needs a two-arm environment (robosuite:TwoArmLift), not FetchReach-v4" in err


def test_transitions_subset():
    t = Transitions(torch.arange(6.0).reshape(3, 2), torch.zeros(3, 1), torch.ones(3, 2))
    assert len(t.subset(torch.tensor([0, 2]))) == 2


def test_annealed_weight_is_constant_then_linear_to_zero():
    assert annealed_weight(0.1, 10_000) == 0.1  # no schedule
    assert annealed_weight(0.1, 10_000, start=5_000, steps=0) == 0.1
    assert annealed_weight(0.1, 5_000, start=5_000, steps=1_000) == 0.1
    assert annealed_weight(0.1, 5_500, start=5_000, steps=1_000) == pytest.approx(0.05)
    assert annealed_weight(0.1, 6_000, start=5_000, steps=1_000) == 0.0
    assert annealed_weight(0.1, 9_000, start=5_000, steps=1_000) == 0.0
    with pytest.raises(ConfigError, match="synergy_anneal_start/synergy_anneal_steps"):
        resolve(["learner"], toml={"learner": {"synergy_anneal_steps": -1}})
