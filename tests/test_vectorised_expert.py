"""The vectorised expert teacher (``ldpd.teacher.vectorised``) against the reference.

The reference is ``Teacher({"model": "ldpd_expert/v1"}).decide(scene)``: the enhancer, the ReAct
loop through litellm with the in-process expert model and its tool calls, the Safety Checker and
``teacher_probs``, one env after the other with one Teacher (one priority-noise stream). The
vectorised path must give the same decision for every state, action for action and probs bit for
bit, and its Safety Checker the same result as ``SafetyChecker.check``.

States come from ``BatchedMergeEnv`` episodes of every scenario x density, driven by the teacher's
own actions with 20 % random valid actions mixed in (so there are conflicts, corrections and
states the expert alone would not reach), taken at every step (finished episodes are reset).

``test_decisions_equal_reference`` checks 176 states per scenario x density (1 056 in all; 1 000
per cell with ``LDPD_FULL_EQUALITY=1``). Its reference
decisions are computed for real through litellm and kept in pytest's cache directory, keyed by
the states and the sources of the reference path (a first run, or one after those sources
change, computes them: a few minutes); every run also recomputes a live subset (every 16th step)
against a fresh Teacher, so a stale cache cannot hide a difference.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import pathlib

import numpy as np
import pytest

from ldpd.bench.teacher import drive_states
from ldpd import native
from ldpd.teacher import vectorised
from ldpd.teacher.vectorised import (
    VectorisedSafetyChecker,
    VectorisedTeacher,
    decide_batch,
    pyround,
    pyround_array,
    stack_scenes,
    teacher_probs_batch,
)

CELLS = [(s, d) for s in (1, 2) for d in ("easy", "medium", "hard")]
# 4 envs x 44 steps = 176 states per scenario x density, 1 056 in all (the suite's size);
# LDPD_FULL_EQUALITY=1: 8 x 125 = 1 000 per scenario x density (6 000, minutes: run once per change)
FULL_ENVS, FULL_STEPS = (8, 125) if os.environ.get("LDPD_FULL_EQUALITY") else (4, 44)
assert len(CELLS) * FULL_ENVS * FULL_STEPS >= 1000
LIVE_EVERY = 16
FIELDS = ("action", "probs", "valid", "corrected", "fallback", "proposed")
SRC = pathlib.Path(__file__).resolve().parents[1] / "src" / "ldpd"
# what the reference decision depends on besides the states
# (plus the Teacher's and the Safety Checker's default settings, by value)
REFERENCE_SOURCES = ("teacher/enhancer.py", "teacher/tools.py", "teacher/expert.py", "teacher/planner.py",
                     "teacher/llm.py", "teacher/cache.py", "teacher/teacher.py", "teacher/safety_checker.py",
                     "sim/physics.py", "sim/xp.py", "envs/scene.py", "envs/road.py", "vocab.py")


def _seed(scenario: int, density: str) -> int:
    return 100 * scenario + ("easy", "medium", "hard").index(density)


def _reference_teacher():
    from ldpd.teacher.teacher import Teacher

    return Teacher({"model": "ldpd_expert/v1"})


def _stack(decisions: list, A: int) -> dict:
    """[n, A, ...] arrays of a list of TeacherDecisions (all with A slots)."""
    out = {}
    for f in FIELDS:
        vals = [np.asarray(getattr(d, f)) for d in decisions]
        assert all(v.shape[0] == A for v in vals)
        out[f] = np.stack(vals)
    return out


def _mismatches(ref: dict, vec: dict) -> list[int]:
    bad = np.zeros(ref["action"].shape[0], dtype=bool)
    for f in FIELDS:
        r, v = ref[f], vec[f]
        assert r.dtype == v.dtype, f
        diff = r != v
        bad |= diff.reshape(diff.shape[0], -1).any(axis=1)
    return [int(i) for i in np.flatnonzero(bad)]


def _digest(states: list, extra: str) -> str:
    from ldpd.teacher import teacher as T

    h = hashlib.sha256(extra.encode())
    h.update(repr(sorted(T.DEFAULTS.items())).encode())
    h.update(repr(sorted(getattr(T, "SAFETY_DEFAULTS", {}).items())).encode())
    for rel in REFERENCE_SOURCES:
        p = SRC / rel
        h.update(rel.encode() + (p.read_bytes() if p.exists() else b"-"))
    try:
        import litellm

        h.update(str(getattr(litellm, "__version__", "")).encode())
    except Exception:  # noqa: BLE001
        pass
    for scenes in states:
        for s in scenes:
            for a in (s.vid, s.kind, s.x, s.y, s.heading, s.speed, s.length, s.width, s.lane, s.target_lane,
                      s.target_speed, s.speed_index, s.crashed, s.timer, s.agent_vehicle, s.action_mask,
                      s.impact if s.impact is not None else np.zeros(0)):
                h.update(np.ascontiguousarray(a).tobytes())
            h.update(f"{s.t!r} {s.step}".encode())
    return h.hexdigest()[:32]


def _cache_dir(request) -> pathlib.Path | None:
    cache = getattr(request.config, "cache", None)
    return pathlib.Path(cache.mkdir("ldpd_vectorised_expert")) if cache is not None else None


def _counts(states, vec) -> dict:
    n_cav = int(vec["valid"].sum())
    return {"states": vec["action"].shape[0], "cav_decisions": n_cav,
            "corrected": int(vec["corrected"].sum()), "fallback": int(vec["fallback"].sum()),
            "actions": np.bincount(vec["action"][vec["valid"]], minlength=5).tolist()}


# ----------------------------------------------------------------------------------------------
# exact arithmetic helpers
# ----------------------------------------------------------------------------------------------
def test_pyround_is_python_round():
    rng = np.random.default_rng(0)
    base = [rng.uniform(-200, 200, 20000), rng.uniform(-1, 1, 5000), np.exp(rng.uniform(-12, 22, 5000)),
            np.arange(-400, 400) / 8.0, np.array([0.0, -0.0, 0.05, -0.05, 0.15, 0.25, 2.675, 1.005, 1e9, -1e9])]
    for nd in (1, 2, 6):
        # decimal halves and their neighbours: where np.round and round() part ways
        halves = (np.round(rng.uniform(-500, 500, 5000), nd) + 0.5 * 10.0 ** -nd)
        v = np.concatenate(base + [halves])
        v = np.concatenate([v, np.nextafter(v, np.inf), np.nextafter(v, -np.inf)])
        mine = pyround(v, nd)
        ref = np.array([round(float(a), nd) for a in v])
        assert np.array_equal(mine, ref)
        assert np.array_equal(np.signbit(mine), np.signbit(ref))
        # the numpy arithmetic (no compiler) gives the same bits as the C one (pyround.c)
        assert np.array_equal(pyround_array(v, nd), mine)
        assert np.array_equal(np.signbit(pyround_array(v, nd)), np.signbit(mine))
    assert np.isnan(pyround(np.array([math.nan]), 1)[0]) and pyround(np.array([math.inf]), 1)[0] == math.inf
    assert pyround(np.array([[1.25, 2.35]]), 1).shape == (1, 2) and pyround(2.675, 2) == 2.67
    assert pyround(2.675, 2).shape == ()  # a scalar stays one, as with the numpy version
    # the C rounding ran (gcc is here)
    assert native.load(vectorised._PYROUND, "", vectorised._declare_pyround) is not None


def test_teacher_probs_batch_is_teacher_probs():
    from ldpd.teacher.teacher import teacher_probs

    rng = np.random.default_rng(1)
    B, A = 64, 8
    mask = rng.random((B, A, 5)) < 0.6
    mask[:3, 0] = False  # empty rows
    alive = rng.random((B, A)) < 0.8
    action = np.where(alive, rng.integers(0, 5, (B, A)), -1)
    for eps in (0.0, 0.01, 0.3):
        out = teacher_probs_batch(action, mask, alive, eps)
        for b in range(B):
            assert np.array_equal(out[b], teacher_probs(action[b], mask[b], alive[b], eps))


# ----------------------------------------------------------------------------------------------
# the teacher's decision
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("scenario,density", CELLS)
def test_decisions_equal_reference(scenario, density, request):
    states = drive_states(scenario, density, num_envs=FULL_ENVS, steps=FULL_STEPS,
                          seed=_seed(scenario, density), explore=0.2)
    A = int(states[0][0].agent_vehicle.shape[0])
    flat = [s for scenes in states for s in scenes]
    vt = VectorisedTeacher()
    vec = _stack([d for scenes in states for d in vt.decide_batch(scenes)], A)

    # 1) live: a fresh Teacher on every LIVE_EVERY-th step against a fresh vectorised teacher
    live_steps = range(0, FULL_STEPS, LIVE_EVERY)
    ref_t, vec_t = _reference_teacher(), VectorisedTeacher()
    live_ref = _stack([ref_t.decide(s) for k in live_steps for s in states[k]], A)
    live_vec = _stack([d for k in live_steps for d in vec_t.decide_batch(states[k])], A)
    bad = _mismatches(live_ref, live_vec)
    assert not bad, f"live: {len(bad)} of {live_ref['action'].shape[0]} states differ, first {bad[:5]}"
    assert ref_t.stats_dict()["teacher/fallbacks"] == 0

    # 2) all states: one Teacher over every step, computed through litellm (cached by content)
    key = _digest(states, f"{scenario}/{density}/{FULL_ENVS}/{FULL_STEPS}")
    cdir = _cache_dir(request)
    path = cdir / f"s{scenario}_{density}_{key}.npz" if cdir is not None else None
    if path is not None and path.exists():
        with np.load(path) as z:
            ref = {f: z[f] for f in FIELDS}
    else:
        ref_t = _reference_teacher()
        ref = _stack([ref_t.decide(s) for s in flat], A)
        if path is not None:
            for old in path.parent.glob(f"s{scenario}_{density}_*.npz"):
                old.unlink()
            buf = io.BytesIO()
            np.savez_compressed(buf, **ref)
            path.write_bytes(buf.getvalue())
    bad = _mismatches(ref, vec)
    counts = _counts(states, vec)
    print(f"scenario {scenario} {density}: {counts}, live subset {live_ref['action'].shape[0]} states")
    assert counts["states"] == FULL_ENVS * FULL_STEPS  # x 6 cells >= 1 000 states in all
    assert not bad, f"{len(bad)} of {len(flat)} states differ, first {bad[:5]}"


def test_merge_env_scenes_and_single_scene_api():
    """Scenes of the highway backend (MergeEnv.scene()), decide() on one scene, decide_batch()."""
    from ldpd.envs.merge import MergeEnv

    env = MergeEnv(config={"scenario": 2, "density": "medium"})
    env.reset(seed=3)
    ref, vt = _reference_teacher(), VectorisedTeacher()
    scenes = []
    for k in range(20):
        sc = env.scene()
        scenes.append(sc)
        r, v = ref.decide(sc), vt.decide(sc)
        for f in FIELDS:
            assert np.array_equal(getattr(r, f), getattr(v, f)), (k, f)
        assert len(v.reasoning) == sc.agent_vehicle.shape[0]
        _, _, term, trunc, _ = env.step(np.where(r.valid, r.action, 1))
        if term or trunc:
            break
    # a fresh teacher per call, and scenes of different sizes in one batch
    ds = decide_batch(scenes[::5])
    ref = _reference_teacher()
    for sc, d in zip(scenes[::5], ds):
        r = ref.decide(sc)
        for f in FIELDS:
            assert np.array_equal(getattr(r, f), getattr(d, f)), f


def test_fallback_path_matches_reference():
    """An alive slot whose mask allows nothing: the planner's answer is unavailable, both fall
    back to the Safety Checker's safe action (drawing its noise first) and count it."""
    states = drive_states(1, "medium", num_envs=4, steps=40, seed=11, explore=0.2)
    ref, vt = _reference_teacher(), VectorisedTeacher()
    n = 0
    for k in range(5, 40, 5):
        scenes = []
        for b, s in enumerate(states[k]):
            live = np.flatnonzero(s.agent_vehicle >= 0)
            if b % 2 == 0 and live.size:
                s.action_mask = s.action_mask.copy()
                s.action_mask[live[0]] = False
            if b == 3 and k == 20:  # no alive CAV at all: no plan, no check, no noise drawn
                s.agent_vehicle = np.full_like(s.agent_vehicle, -1)
            scenes.append(s)
        rd = [ref.decide(s) for s in scenes]
        vd = vt.decide_batch(scenes)
        for r, v in zip(rd, vd):
            for f in FIELDS:
                assert np.array_equal(getattr(r, f), getattr(v, f)), f
            # the vectorised reasoning is the reference's annotations without the model's text
            assert all(a.endswith(b) for a, b in zip(r.reasoning, v.reasoning))
            n += int(r.fallback.sum())
    assert n > 0 and vt.counters["fallbacks"] == n


def test_constructor_validation():
    with pytest.raises(ValueError):
        VectorisedTeacher({"model": "openai/gpt-4o"})
    with pytest.raises(ValueError):
        VectorisedTeacher({"no_such_key": 1})
    assert VectorisedTeacher(safety={"teacher": False}).checker is None


# ----------------------------------------------------------------------------------------------
# the Safety Checker
# ----------------------------------------------------------------------------------------------
def _same_result(a, b) -> bool:
    if not (np.array_equal(a.actions, b.actions) and np.array_equal(a.corrected, b.corrected)
            and np.array_equal(a.priority, b.priority)
            and np.array_equal(a.min_margin, b.min_margin, equal_nan=True)
            and np.array_equal(a.predicted_collision, b.predicted_collision) and list(a.order) == list(b.order)
            and np.array_equal(a.collision_after, b.collision_after)):
        return False
    ca = {int(i): {int(k): (bool(c), float(m)) for k, (c, m) in v.items()} for i, v in a.candidates.items()}
    return ca == b.candidates


@pytest.mark.parametrize("scenario,density", CELLS)
def test_safety_checker_batch_equals_check(scenario, density):
    from ldpd.teacher.safety_checker import SafetyChecker

    rng = np.random.default_rng(_seed(scenario, density))
    # random-driven episodes (crash-prone states) and teacher-driven ones
    seed = _seed(scenario, density)
    states = (drive_states(scenario, density, num_envs=4, steps=48, seed=seed + 1, explore=1.0)[::5]
              + drive_states(scenario, density, num_envs=4, steps=48, seed=seed + 2, explore=0.2)[5::20])
    ref, vec = SafetyChecker(seed=0), VectorisedSafetyChecker(seed=0)
    n = corrected = 0
    for scenes in states:
        sb = stack_scenes(scenes)
        proposals = vec_teacher_proposals(sb)
        sets = [np.full((sb.B, sb.A), 1), proposals,
                (rng.random(sb.action_mask.shape) * sb.action_mask).argmax(axis=2),
                np.where(sb.action_mask[:, :, 2], 2, np.where(sb.action_mask[:, :, 0], 0, 4))]
        for acts in sets:
            rr = [ref.check(s, acts[b, :s.agent_vehicle.shape[0]]) for b, s in enumerate(scenes)]
            vr = vec.check_batch(sb, acts).results()
            for b in range(sb.B):
                assert _same_result(rr[b], vr[b]), (b, rr[b].actions, vr[b].actions)
                n += 1
                corrected += int(rr[b].corrected.sum())
    print(f"safety checker, scenario {scenario} {density}: {n} checks, {corrected} corrections, "
          f"{ref.stats['unsafe']} unsafe agents, {ref.stats['rollouts']} rollouts")
    assert n >= 190
    assert corrected > 0
    s_ref = dict(ref.stats, time_s=0.0)
    assert s_ref == dict(vec.stats, time_s=0.0)


def vec_teacher_proposals(sb):
    from ldpd.teacher.vectorised import expert_proposals

    return np.where(sb.alive, expert_proposals(sb).action, 1)


def test_multiblock_rollout_is_predict():
    """One rollout of B padded blocks gives, block by block, predict() on each scene alone."""
    from ldpd.sim.physics import predict
    from ldpd.teacher.vectorised import _rollout

    states = drive_states(2, "hard", num_envs=4, steps=40, seed=21, explore=0.3)
    rng = np.random.default_rng(2)
    for scenes in states[5::10]:
        sb = stack_scenes(scenes)
        acts = (rng.random(sb.action_mask.shape) * sb.action_mask).argmax(axis=2)
        idx = np.array([0, 1, 2, 3, 1, 0])  # repeated blocks too
        tr = _rollout(sb.sim_state(), idx, acts[idx], 5, "idle")
        for k, b in enumerate(idx):
            s = scenes[b]
            ref = predict(s, acts[b, :s.agent_vehicle.shape[0]], 5, follow_up="idle")
            n = s.n
            assert np.array_equal(tr.x[:, k, :n], ref.x)
            assert np.array_equal(tr.lane[:, k, :n], ref.lane)
            assert np.array_equal(tr.target_lane[:, k, :n], ref.target_lane)
            assert np.array_equal(tr.crashed[:, k, :n], ref.crashed)
            assert np.array_equal(tr.present[:, k, :n], ref.present)
            assert not tr.present[:, k, n:].any()


def test_teachers_of_a_population_decide_in_one_batch_as_alone():
    # three runs' teachers (seeds 0, 1, 2: three noise streams), one batch of their envs
    # (TeacherTransform in a population): each decides and counts as it would alone
    from ldpd.teacher.vectorised import decide_groups

    states = drive_states(2, "hard", num_envs=6, steps=40, seed=3, explore=0.3)
    alone = [VectorisedTeacher(seed=k) for k in range(3)]
    together = [VectorisedTeacher(seed=k) for k in range(3)]
    corrections = 0
    for scenes in states:
        parts = [scenes[0:1], scenes[1:4], scenes[4:6]]  # groups of 1, 3 and 2 envs
        ref = [t.decide_batch(p) for t, p in zip(alone, parts)]
        got = decide_groups(together, stack_scenes(scenes), [1, 3, 2]).decisions()
        flat = [d for r in ref for d in r]
        for a, b in zip(flat, got):
            for f in FIELDS:
                assert np.array_equal(getattr(a, f), getattr(b, f)), f
            assert a.reasoning == b.reasoning
        corrections += sum(int(d.corrected.sum()) for d in flat)
    assert corrections > 0  # the Safety Checker's corrections (and its noise) were exercised
    for a, b in zip(alone, together):
        sa, sb = a.stats_dict(), b.stats_dict()
        assert sa.keys() == sb.keys()
        for k in sa:
            if not k.endswith("_s"):
                assert sa[k] == sb[k], k
        assert a.checker.rng.random() == b.checker.rng.random()  # the same place in its stream
    other = VectorisedTeacher({"epsilon": 0.2})
    with pytest.raises(ValueError, match="settings differ"):
        decide_groups([alone[0], other], stack_scenes(states[0][:2]), [1, 1])


def _same_batch(a, b) -> None:
    """Two SceneBatches hold the same arrays (NaN where NaN), dtypes included."""
    assert (a.B, a.N, a.A) == (b.B, b.N, b.A)
    for k in ("present", "impact", "agent_vehicle", "action_mask", "n_slots", "t", "step",
              "target_speeds"):
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True), k
    assert a.vehicles.keys() == b.vehicles.keys()
    for k, x in a.vehicles.items():
        y = b.vehicles[k]
        assert x.dtype == y.dtype and np.array_equal(x, y), k
    assert (a.road, a.hv_params, a.dt, a.frames, a.remove_exited) == \
        (b.road, b.hv_params, b.dt, b.frames, b.remove_exited)


@pytest.mark.parametrize("scenario, density, backend, remove_exited", [
    (1, "hard", "numpy", True), (2, "medium", "numpy", False), (2, "hard", "torch", True)])
def test_scene_batch_from_the_env_arrays_is_stack_scenes(scenario, density, backend, remove_exited):
    """The teacher's Scene-free path: ``scene_batch(env, envs)`` from BatchedMergeEnv's arrays
    is ``stack_scenes(env.scenes(envs))`` field for field, on every step of expert-driven
    episodes with 20 % random actions (crashed CAVs, vehicles gone past the road's end with
    remove_exited, resets), for all envs and for a subset in another order; and the decisions
    from both are the same."""
    B = 6
    crashed = dead = gone = 0
    last = {}

    def check(env):
        nonlocal crashed, dead, gone
        for envs in (None, [4, 1, 3]):
            _same_batch(vectorised.scene_batch(env, envs), stack_scenes(env.scenes(envs)))
        sb = vectorised.scene_batch(env)
        crashed += int(sb.crashed[sb.present].sum())
        dead += int(((sb.kind == 0) & sb.present).sum() - (sb.agent_vehicle >= 0).sum())
        pres = np.asarray(env.st.present).reshape(B, -1)
        later = np.cumsum(pres[:, ::-1], axis=1)[:, ::-1] > 0
        gone += int((later & ~pres).sum())  # rows gone before one still there: compacted
        last["env"] = env

    # an episode's length (vehicles reach the road's end); the last states of finished
    # episodes too, crashed vehicles among them
    drive_states(scenario, density, B, 100, seed=5, explore=0.2, array_backend=backend,
                 env_config={"remove_exited": remove_exited}, visit=check)
    env = last["env"]
    assert crashed > 0 and dead > 0 and (gone > 0 or not remove_exited)
    a, b = VectorisedTeacher(), VectorisedTeacher()
    da, db = a.decide_arrays(vectorised.scene_batch(env)), b.decide_arrays(env.scenes())
    for f in FIELDS:
        assert np.array_equal(getattr(da, f), getattr(db, f)), f
