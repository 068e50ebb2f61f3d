"""Students: the loss ignores masked slots, distillation numbers, the one update per algorithm."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from ldpd.config import algo_config
from ldpd.environment import make_env
from ldpd.students.algorithms import explained_variance, make_algorithm, prepare_batch
from ldpd.students.distill import kl_divergence, kl_to_teacher, kl_weight
from ldpd.teacher.teacher import teacher_probs
from ldpd.students.networks import make_actor, make_critic


def algo_cfg(name: str, **kw):
    cfg = algo_config({"name": name})
    for k, v in kw.items():
        OmegaConf.update(cfg, k, v)
    return cfg


def build(name: str, state_shape=(12, 8), **kw):
    torch.manual_seed(0)
    actor = make_actor((5, 7), 5, [32, 32])
    critic = make_critic(state_shape, (5, 7), [32, 32])
    return make_algorithm(algo_cfg(name, **kw), actor, critic)


@pytest.fixture(scope="module")
def batch():
    # scenario 1 medium: 6 slots for 4-6 CAVs; with terminate_on=never crashed CAVs stay dead
    # slots while the episode goes on
    env = make_env(1, "medium", seed=4, terminate_on="never")
    torch.manual_seed(1)
    actor = make_actor((5, 7), 5, [32, 32])
    with torch.no_grad():
        td = env.rollout(100, actor, break_when_any_done=False)
    assert (~td["agents", "alive"]).any()
    return td


def loss_of(algo, td):
    out = algo.loss_module(td)
    return float(out["loss_objective"] + out["loss_critic"] + out["loss_entropy"])


@pytest.mark.parametrize("name", ["maa2c", "mappo"])
def test_loss_ignores_dead_slots(name, batch):
    algo = build(name)
    td = prepare_batch(batch.clone(), 0.05)
    with torch.no_grad():
        algo.advantage(td)
    before = loss_of(algo, td)
    dead = ~td["agents", "alive"]
    poked = td.clone()
    obs = poked["agents", "observation"]
    obs[dead] = torch.randn_like(obs[dead]) * 100
    poked["agents", "action"][dead] = 4 - poked["agents", "action"][dead]
    poked["agents", "advantage"][dead] = 1e6
    poked["agents", "value_target"][dead] = -1e6
    poked["agents", "action_log_prob"][dead] = -30.0
    assert loss_of(algo, poked) == pytest.approx(before, rel=1e-6, abs=1e-6)
    # and an alive slot's data does matter
    alive = td["agents", "alive"]
    poked2 = td.clone()
    poked2["agents", "advantage"][alive] += 1.0
    assert loss_of(algo, poked2) != pytest.approx(before, rel=1e-6)


def test_per_agent_terminal_when_a_cav_dies(batch):
    td = prepare_batch(batch.clone(), 0.05)
    died = td["agents", "alive"] & ~td["next", "agents", "alive"]
    assert td["next", "agents", "terminated"].squeeze(-1)[died].all()
    raw = batch["next", "agents", "reward"]
    assert torch.allclose(td["next", "agents", "reward"], raw * 0.05)


def test_global_reward_is_the_mean_over_acting_cavs():
    # one step, three slots: CAV 0 earns 0.8, CAV 1 crashes (-200 + 0.5), slot 2 is dead
    from tensordict import TensorDict
    reward = torch.tensor([[[0.8], [-199.5], [0.0]]])
    alive = torch.tensor([[True, True, False]])
    td = TensorDict({("agents", "alive"): alive,
                     ("next", "agents", "alive"): torch.tensor([[True, False, False]]),
                     ("next", "agents", "reward"): reward,
                     ("next", "done"): torch.tensor([[False]]),
                     ("next", "terminated"): torch.tensor([[False]])}, [1])
    out = prepare_batch(td.clone(), 0.05, "global")["next", "agents", "reward"]
    team = (0.8 - 199.5) / 2  # the env's team reward: the mean over the two CAVs that acted
    assert out.squeeze(-1)[0].tolist() == pytest.approx([team * 0.05, team * 0.05, 0.0])
    local = prepare_batch(td.clone(), 0.05, "local")["next", "agents", "reward"]
    assert local.squeeze(-1)[0].tolist() == pytest.approx([0.04, -9.975, 0.0])
    with pytest.raises(ValueError, match="algo.reward_type='team'.*local, global, regional"):
        prepare_batch(td.clone(), 0.05, "team")
    # regional: the env's own figure (ldpd.envs.reward.regional_rewards), scaled
    with pytest.raises(ValueError, match="regional_reward"):  # an env built without it
        prepare_batch(td.clone(), 0.05, "regional")
    td["next", "agents", "regional_reward"] = torch.tensor([[[-99.35], [-99.35], [0.0]]])
    out = prepare_batch(td.clone(), 0.05, "regional")["next", "agents", "reward"]
    assert out.squeeze(-1)[0].tolist() == pytest.approx([-4.9675, -4.9675, 0.0])


def test_global_reward_on_an_episode_equals_the_envs_team_reward(batch):
    td = prepare_batch(batch.clone(), 1.0, "global")
    r = td["next", "agents", "reward"].squeeze(-1)
    acting = batch["agents", "alive"]
    raw = batch["next", "agents", "reward"].squeeze(-1)
    for t in range(r.shape[0]):
        if acting[t].any():
            team = float(raw[t][acting[t]].mean())
            assert r[t][acting[t]].tolist() == pytest.approx([team] * int(acting[t].sum()),
                                                             abs=1e-5)
        assert (r[t][~acting[t]] == 0).all()


def test_unmasked_actor_puts_probability_on_unavailable_actions():
    from tensordict import TensorDict
    obs = torch.randn(1, 2, 5, 7)
    mask = torch.tensor([[[True, True, False, True, True], [True] * 5]])
    probs = {}
    for masked in (True, False):
        torch.manual_seed(0)
        actor = make_actor((5, 7), 5, [32, 32], masked=masked)
        td = TensorDict({("agents", "observation"): obs, ("agents", "action_mask"): mask}, [1])
        probs[masked] = actor.get_dist(td).probs
    assert probs[True][0, 0, 2] == 0  # the lane change that does not exist (masked)
    assert probs[False][0, 0, 2] > 0  # lineage's action_masking=False: still on offer
    assert torch.allclose(probs[False].sum(-1), torch.ones(1, 2))
    # with every action available the two are the same distribution
    assert torch.allclose(probs[True][0, 1], probs[False][0, 1])


@pytest.mark.parametrize("name", ["maa2c", "mappo", "maacktr"])
def test_update_changes_policy_and_reports_diagnostics(name, batch):
    algo = build(name)
    before = [p.detach().clone() for p in algo.actor.parameters()]
    logs = algo.update(batch.clone())
    after = list(algo.actor.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after))
    for key in ("loss_objective", "loss_critic", "entropy", "approx_kl", "explained_variance"):
        assert key in logs and math.isfinite(logs[key])
    # clipfrac is PPO's (|ratio - 1| > clip_epsilon): only the algorithm that clips reports it
    assert ("clipfrac" in logs) == (name == "mappo")
    assert 0 < logs["entropy"] <= math.log(5) + 1e-6


def test_kl_value_and_gradient_on_known_distributions():
    p_t = torch.tensor([[0.7, 0.2, 0.1, 0.0, 0.0]])
    logits = torch.zeros(1, 5, requires_grad=True)  # uniform student
    logp = torch.log_softmax(logits, -1)
    kl = kl_divergence(p_t, logp)
    expect = sum(p * math.log(p / 0.2) for p in (0.7, 0.2, 0.1))
    assert float(kl.detach()) == pytest.approx(expect, rel=1e-6)
    kl.sum().backward()
    # d KL / d logits = softmax(logits) - p_T
    assert torch.allclose(logits.grad, torch.full((1, 5), 0.2) - p_t, atol=1e-6)
    # a masked student action (-inf logit) where the teacher has zero mass stays finite
    logp_masked = torch.log_softmax(torch.tensor([[0.0, 0.0, 0.0, -float("inf"), 0.0]]), -1)
    assert math.isfinite(float(kl_divergence(p_t, logp_masked)))


def test_teacher_distribution_masks_and_floors():
    mask = np.array([[True, True, False, True, True]])
    p = teacher_probs(np.array([3]), mask, np.array([True]), epsilon=0.01)
    assert p[0, 2] == 0 and float(p.sum()) == pytest.approx(1.0)
    assert float(p[0, 3]) == pytest.approx(0.97) and float(p[0, 0]) == pytest.approx(0.01)


def test_kl_to_teacher_only_valid_alive_slots():
    actor = make_actor((5, 7), 5, [16])
    td = make_env(1, "easy", seed=0).reset()
    n = td["agents", "alive"].shape[0]
    mask = td["agents", "action_mask"]
    td["agents", "teacher_probs"] = torch.from_numpy(teacher_probs(
        np.ones(n, dtype=np.int64), mask.numpy(), np.ones(n, dtype=bool), 0.01))
    td["agents", "teacher_valid"] = torch.zeros(n, dtype=torch.bool)
    assert kl_to_teacher(actor, td) is None
    td["agents", "teacher_valid"][0] = True
    kl = kl_to_teacher(actor, td)
    logp = torch.log_softmax(actor.get_dist(td).logits, -1)[0]
    assert float(kl) == pytest.approx(float(kl_divergence(td["agents", "teacher_probs"][0], logp)))


def test_lambda_schedule_linear_to_zero():
    assert kl_weight(0, 10.0, 2000) == 10.0
    assert kl_weight(1000, 10.0, 2000) == pytest.approx(5.0)
    assert kl_weight(1999, 10.0, 2000) == pytest.approx(0.005)
    assert kl_weight(2000, 10.0, 2000) == 0.0 and kl_weight(5000, 10.0, 2000) == 0.0


def test_lambda_floor_holds_the_schedule_up():
    """teaching.lambda_floor: the paper's line down to the floor, then the floor to the end."""
    assert kl_weight(0, 10.0, 2000, floor=0.5) == 10.0
    assert kl_weight(1000, 10.0, 2000, floor=0.5) == pytest.approx(5.0)
    assert kl_weight(1950, 10.0, 2000, floor=0.5) == 0.5  # the line is at 0.25 here
    assert kl_weight(2000, 10.0, 2000, floor=0.5) == 0.5 == kl_weight(19999, 10.0, 2000, 0.5)
    assert kl_weight(10, 10.0, 0, floor=0.5) == 0.5  # no teaching phase: the floor throughout


def test_lambda_floor_until_decays_the_floor_to_zero():
    """teaching.lambda_floor_until=10000: the floor falls linearly from the end of teaching
    (episode 2 000) to 0 at episode 10 000, and stays 0 (the teacher off) after it."""
    assert kl_weight(1000, 10.0, 2000, 1.0, floor_until=10000) == pytest.approx(5.0)
    assert kl_weight(1950, 10.0, 2000, 1.0, floor_until=10000) == 1.0  # the floor, not 0.25
    assert kl_weight(2000, 10.0, 2000, 1.0, floor_until=10000) == 1.0
    assert kl_weight(6000, 10.0, 2000, 1.0, floor_until=10000) == pytest.approx(0.5)
    assert kl_weight(9000, 10.0, 2000, 1.0, floor_until=10000) == pytest.approx(0.125)
    assert kl_weight(10000, 10.0, 2000, 1.0, floor_until=10000) == 0.0
    assert kl_weight(19999, 10.0, 2000, 1.0, floor_until=10000) == 0.0
    with pytest.raises(ValueError, match="floor_until=2000"):
        kl_weight(100, 10.0, 2000, 1.0, floor_until=2000)  # no span after teaching to decay over


# ------------------------------------------------------------------ diagnostics (CleanRL's)
def record_policy_diagnostics(algo):
    """Wrap ``policy_diagnostics`` to keep every minibatch's values. ``update`` hands it the
    logits of the step's own forward; they must give exactly what a forward of the actor
    before the step gives."""
    seen = []
    inner = algo.policy_diagnostics

    def spy(mb, logits=None):
        out = inner(mb, logits)
        assert logits is not None and out == inner(mb)  # bit for bit, not approximately
        seen.append(out)
        return out

    algo.policy_diagnostics = spy
    return seen


def with_collection_actor(algo):
    """``algo`` with the weights of the actor that collected the ``batch`` fixture."""
    torch.manual_seed(1)
    algo.actor.load_state_dict(make_actor((5, 7), 5, [32, 32]).state_dict())
    return algo


def test_policy_diagnostics_zero_while_the_policy_is_unchanged(batch):
    """The first minibatch of a batch sees the collection-time policy: ratio 1 everywhere."""
    algo = with_collection_actor(build("mappo"))
    flat = batch.clone().reshape(-1)
    d = algo.policy_diagnostics(flat)
    assert d["approx_kl"] == pytest.approx(0.0, abs=1e-6) and d["clipfrac"] == 0.0
    # the same numbers as the first minibatch of an update (MAPPO: 4 epochs x 1 minibatch)
    seen = record_policy_diagnostics(algo)
    logs = algo.update(batch.clone())
    assert len(seen) == 4
    assert seen[0]["approx_kl"] == pytest.approx(0.0, abs=1e-6) and seen[0]["clipfrac"] == 0.0
    assert seen[1]["approx_kl"] > 1e-6  # after one step the policy moved
    # averaged over the minibatches, not measured after the update
    assert logs["approx_kl"] == pytest.approx(sum(s["approx_kl"] for s in seen) / 4, rel=1e-12)
    assert logs["clipfrac"] == pytest.approx(sum(s["clipfrac"] for s in seen) / 4, rel=1e-12)


def test_a2c_single_step_reports_no_policy_change(batch):
    """MAA2C's one step per batch: the only minibatch precedes the step, so approx_kl is 0 (the
    old post-update measurement reported the step's own change instead)."""
    algo = with_collection_actor(build("maa2c"))
    logs = algo.update(batch.clone())
    assert logs["approx_kl"] == pytest.approx(0.0, abs=1e-6) and "clipfrac" not in logs


def test_policy_diagnostics_hand_computed(batch):
    algo = with_collection_actor(build("mappo", clip_epsilon=0.1))
    with torch.no_grad():  # a policy that differs from the collection-time one
        for p in algo.actor.parameters():
            p.add_(0.15 * torch.randn_like(p))
    flat = batch.clone().reshape(-1)
    d = algo.policy_diagnostics(flat)
    alive = flat["agents", "alive"]
    with torch.no_grad():
        new = algo.actor.get_dist(flat.clone()).log_prob(flat["agents", "action"])
    lr = (new - flat["agents", "action_log_prob"])[alive].double().numpy()
    r = np.exp(lr)
    assert d["approx_kl"] == pytest.approx(float(np.mean((r - 1) - lr)), rel=1e-5)
    assert d["clipfrac"] == pytest.approx(float(np.mean(np.abs(r - 1) > 0.1)), abs=1e-6)
    assert d["approx_kl"] > 0 and 0 < d["clipfrac"] < 1
    # dead slots do not count: poke them and nothing changes
    poked = flat.clone()
    poked["agents", "action_log_prob"][~alive] = -50.0
    assert algo.policy_diagnostics(poked) == d


def test_explained_variance_on_a_constructed_batch():
    target = torch.tensor([[1.0, 2.0, 9.0], [3.0, 5.0, -7.0]]).unsqueeze(-1)
    value = torch.tensor([[1.5, 1.0, 100.0], [2.0, 6.0, 55.0]]).unsqueeze(-1)
    alive = torch.tensor([[True, True, False], [True, True, False]])
    # by hand over the alive slots: y = 1, 2, 3, 5 (mean 2.75, Var 2.1875);
    # y - v = -0.5, 1, 1, -1 (mean 0.125, Var 0.796875) -> 1 - 0.796875 / 2.1875
    assert explained_variance(value, target, alive) == pytest.approx(1 - 0.796875 / 2.1875)
    assert explained_variance(target, target, alive) == pytest.approx(1.0)
    assert math.isnan(explained_variance(value, torch.ones_like(target), alive))
    assert explained_variance(value, target, torch.zeros_like(alive)) is None


def test_critic_values_in_one_pass_are_torchrl_gaes():
    """``Algorithm.advantage`` runs the critic once over the batch (and again only on the steps
    whose next inputs are not the following step's: episode ends, the last step) and gives
    what TorchRL's GAE gives with the critic as its value network (two full passes): values,
    next values, advantages and value targets, across episode ends."""
    from torchrl.collectors import Collector
    from torchrl.objectives.value import MultiAgentGAE

    from ldpd.students.algorithms import LOSS_KEYS

    env = make_env(1, "hard", num_envs=2, seed=3, backend="batched")
    shape = tuple(env.observation_spec["state"].shape[-2:])
    algo = build("maa2c", state_shape=shape)
    torch.manual_seed(0)
    col = Collector(env, algo.actor, frames_per_batch=200, total_frames=200,
                    auto_register_policy_transforms=False)
    raw = next(iter(col))
    col.shutdown()
    assert raw.shape == (2, 100) and int(raw["next", "done"].sum()) >= 2  # episodes end inside
    ref, new = prepare_batch(raw.clone(), 0.05), prepare_batch(raw.clone(), 0.05)
    gae = MultiAgentGAE(gamma=0.99, lmbda=0.95, value_network=algo.critic, average_gae=False)
    gae.set_keys(**{k: LOSS_KEYS[k] for k in ("value", "reward", "done", "terminated",
                                               "advantage", "value_target")})
    with torch.no_grad():
        gae(ref)
    algo.advantage(new)
    for key in (LOSS_KEYS["value"], ("next", *LOSS_KEYS["value"]), LOSS_KEYS["advantage"],
                LOSS_KEYS["value_target"]):  # float rounding apart (the products' row blocks)
        torch.testing.assert_close(new[key], ref[key], rtol=1e-5, atol=1e-6)


def test_explained_variance_uses_the_values_before_the_update(batch):
    algo = build("maa2c")
    ref = prepare_batch(batch.clone(), 0.05)
    with torch.no_grad():
        v = algo.critic(ref.clone())["agents", "state_value"]  # the critic before any step
        algo.advantage(ref)
    alive = ref["agents", "alive"]
    y = ref["agents", "value_target"].squeeze(-1)[alive].double().numpy()
    vv = v.squeeze(-1)[alive].double().numpy()
    want = 1 - np.var(y - vv) / np.var(y)
    logs = algo.update(batch.clone())
    assert logs["explained_variance"] == pytest.approx(want, rel=1e-5, abs=1e-6)
    with torch.no_grad():  # and not the critic after it
        v_after = algo.critic(ref.clone())["agents", "state_value"].squeeze(-1)[alive]
    after = 1 - np.var(y - v_after.double().numpy()) / np.var(y)
    assert after != pytest.approx(want, rel=1e-6)


def test_extra_teaching_steps_distil_only_with_kl(batch):
    """teaching.extra_steps=kl: after the algorithm's own step, the extra steps minimise only
    lambda * KL. So the critic moves once (as in a plain one-step update from the same start),
    the actor moves on towards the teacher (IDLE on every valid slot here), and the KL ends
    lower than after the one step."""
    td = with_teacher_labels(batch)
    one, distil = build("maa2c"), build("maa2c")
    torch.manual_seed(5)
    one.update(td.clone(), kl_weight=1.0, epochs=1, minibatches=1)
    torch.manual_seed(5)
    distil.update(td.clone(), kl_weight=1.0, epochs=4, minibatches=1, kl_only_after=1)
    for a, b in zip(one.critic.parameters(), distil.critic.parameters()):
        assert torch.allclose(a, b, atol=1e-6)
    moved = [not torch.allclose(a, b) for a, b in zip(one.actor.parameters(),
                                                      distil.actor.parameters())]
    assert any(moved)
    flat = td.reshape(-1)
    with torch.no_grad():
        assert float(kl_to_teacher(distil.actor, flat)) < float(kl_to_teacher(one.actor, flat))


def test_extra_kl_steps_without_any_valid_label_change_nothing(batch):
    """Every teacher answer fell back (or came too late): the KL-only steps have nothing to
    distil and are skipped, so the update is the algorithm's own one step."""
    td = batch.clone()
    mask = td["agents", "action_mask"]
    td["agents", "teacher_probs"] = mask.float() / mask.float().sum(-1, keepdim=True)
    td["agents", "teacher_valid"] = torch.zeros_like(td["agents", "alive"])
    one, distil = build("maa2c"), build("maa2c")
    torch.manual_seed(5)
    one.update(td.clone(), kl_weight=1.0, epochs=1, minibatches=1)
    torch.manual_seed(5)
    logs = distil.update(td.clone(), kl_weight=1.0, epochs=4, minibatches=1, kl_only_after=1)
    for a, b in zip(list(one.actor.parameters()) + list(one.critic.parameters()),
                    list(distil.actor.parameters()) + list(distil.critic.parameters())):
        assert torch.allclose(a, b, atol=1e-6)
    assert "loss_kl_teacher" not in logs


def test_regional_env_when_the_override_also_asks_for_it():
    """algo.reward_type=regional next to env.overrides.regional_reward=true: one value for the
    env, not two (it was a TypeError: multiple values for one keyword)."""
    from ldpd.config import compose_config
    from ldpd.trainer import build_env

    cfg = compose_config(["experiment=smoke", "algo=maacktr", "algo.reward_type=regional",
                          "+env.overrides.regional_reward=true"])
    env = build_env(cfg, 2, 0, backend="batched", regional=True)
    try:
        assert env.cfg["regional_reward"] is True
        assert ("agents", "regional_reward") in env.reward_spec.keys(True, True)
    finally:
        env.close()


def with_teacher_labels(td):
    """``td`` with the teacher's advice on every alive slot (IDLE, smoothed by 0.01)."""
    td = td.clone()
    mask = td["agents", "action_mask"].reshape(-1, 5).numpy()
    n = mask.shape[0]
    td["agents", "teacher_probs"] = torch.from_numpy(teacher_probs(
        np.ones(n, dtype=np.int64), mask, np.ones(n, dtype=bool), 0.01)).reshape(
        *td["agents", "action_mask"].shape).to(td["agents", "observation"].dtype)
    td["agents", "teacher_valid"] = td["agents", "alive"].clone()
    return td


@pytest.mark.parametrize("name,taught", [("maa2c", False), ("mappo", False),
                                         ("maacktr", False), ("maa2c", True)])
def test_update_is_the_plain_torchrl_update(name, taught, batch):
    """The update's shortcuts (one critic pass for GAE, the diagnostics and K-FAC's Fisher pass
    on the loss's own forward, the critic's state product once per step) change the math in
    nothing: in float64, from the same weights and generator state, two updates give the
    weights and logs of the plain path (TorchRL's GAE with the critic as its value network,
    separate forwards, the concatenated first layer: ``ldpd.bench.learner.plain_torchrl_path``)
    to 1e-12; in float32 they differ by rounding only."""
    from ldpd.bench.learner import plain_torchrl_path

    double = batch.apply(lambda t: t.double() if t.is_floating_point() else t)
    # taught: LDPD's teaching update (the loss plus lambda * KL, then KL-only steps)
    kw = dict(kl_weight=1.0, epochs=3, minibatches=1, kl_only_after=1) if taught else {}
    if taught:
        double = with_teacher_labels(double)
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        plain, fast = plain_torchrl_path(build(name)), build(name)
        start = {k: v.clone() for k, v in fast.actor.state_dict().items()}
        logs = []
        for algo in (plain, fast):
            torch.manual_seed(5)
            logs.append([algo.update(double.clone(), **kw) for _ in range(2)])
    finally:
        torch.set_default_dtype(default)
    for a, b in zip(*logs):
        assert a.keys() == b.keys()
        assert all(a[k] == pytest.approx(b[k], rel=1e-9, abs=1e-12) for k in a)
    for net in ("actor", "critic"):
        a, b = getattr(plain, net).state_dict(), getattr(fast, net).state_dict()
        assert max(float((a[k] - b[k]).abs().max()) for k in a) < 1e-12
    # the weights did move: the comparison is not between two untouched networks
    assert max(float((v - start[k]).abs().max()) for k, v in fast.actor.state_dict().items()) > 1e-4


@pytest.mark.parametrize("name,taught,actor_calls,critic_calls", [
    ("maa2c", False, 1, 3), ("maacktr", False, 1, 3), ("mappo", False, 4, 6),
    ("maa2c", True, 1, 3)])
def test_an_update_runs_each_network_only_where_it_must(name, taught, actor_calls,
                                                        critic_calls, batch):
    """The shortcuts are taken, not just harmless: per step the actor runs once (the loss's
    forward; the diagnostics, K-FAC's Fisher and the teacher's KL reuse its logits) and the
    critic once, plus two calls for GAE (the batch, then the steps whose next inputs are
    their own). MAPPO: 4 epochs."""
    algo = build(name)
    calls = {"actor": 0, "critic": 0}
    for key, net in (("actor", algo.actor.module[0].module), ("critic", algo.critic.module)):
        net.register_forward_hook(lambda m, i, o, key=key: calls.__setitem__(key, calls[key] + 1))
    td = with_teacher_labels(batch) if taught else batch.clone()
    algo.update(td, kl_weight=1.0 if taught else 0.0)
    assert calls == {"actor": actor_calls, "critic": critic_calls}
