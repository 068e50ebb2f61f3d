"""`make bench` section "teacher": the expert teacher's time per taught episode, the ReAct loop
through litellm against the vectorised expert on the same states (``ldpd.teacher.vectorised``).

Also ``drive_states``: scenes of teacher-driven batched episodes, which the equality tests use.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from tensordict import TensorDict

from ldpd.envs.scene import Scene
from ldpd.sim.batched import BatchedMergeEnv
from ldpd.teacher.teacher import Teacher
from ldpd.teacher.vectorised import VectorisedTeacher
from ldpd.vocab import IDLE

from . import section


def drive_states(scenario: int = 2, density: str = "hard", num_envs: int = 8, steps: int = 100,
                 seed: int = 0, explore: float = 0.0, teacher: VectorisedTeacher | None = None,
                 env_config: dict | None = None, array_backend: str = "auto",
                 visit=None) -> list[list[Scene]]:
    """Scenes of a ``BatchedMergeEnv`` driven by the vectorised expert teacher (its final
    actions; with probability ``explore`` per CAV and step a random valid action instead),
    ``steps`` decision steps, finished episodes reset. Returns one list of B scenes per step.
    ``visit(env)``, if given, sees the env at every state: each step's, and the last states of
    finished episodes before their reset."""
    env = BatchedMergeEnv({"scenario": scenario, "density": density, **(env_config or {})},
                          num_envs=num_envs, seed=seed, array_backend=array_backend)
    env.reset()
    teacher = teacher or VectorisedTeacher()
    rng = np.random.default_rng(seed + 7919)
    out = []
    B = num_envs
    for _ in range(int(steps)):
        if visit is not None:
            visit(env)
        scenes = env.scenes(range(B))
        out.append(scenes)
        d = teacher.decide_arrays(scenes)
        act = np.where(d.valid, d.action, IDLE)
        if explore > 0:
            mask = d.valid[..., None] & np.asarray(env.action_masks(), dtype=bool)
            pick = rng.random(act.shape) < explore
            u = rng.random(mask.shape) * mask
            act = np.where(pick & d.valid, u.argmax(axis=2), act)
        res = env.step_arrays(np.asarray(act[:, :env.n_agents], dtype=np.int64))
        done = np.asarray(res["done"]).reshape(-1)
        if done.any():
            if visit is not None:
                visit(env)
            env.reset(TensorDict({"_reset": torch.as_tensor(done).reshape(B, 1)}, batch_size=[B]))
    return out


def bench_vectorised(scenario: int = 2, density: str = "hard", num_envs: int = 8, steps: int = 100,
                     seed: int = 0, ref_every: int = 1, repeat: int = 3, reference: bool = True,
                     quiet: bool = False) -> dict:
    """Teacher time per taught episode (``steps`` decision steps x ``num_envs`` envs of expert-driven
    episodes = ``num_envs * steps / 100`` episodes) for (a) the reference ``Teacher.decide`` per
    env through litellm and (b) :class:`VectorisedTeacher`, on the same states. ``ref_every``: time
    the reference on every k-th step only (scaled to all steps). Prints and returns the figures
    (seconds per episode, the ratio, and whether the decisions agreed)."""
    t_drive = time.perf_counter()
    states = drive_states(scenario, density, num_envs, steps, seed)
    t_drive = time.perf_counter() - t_drive
    episodes = num_envs * steps / 100.0
    # (b) vectorised: best of `repeat` passes, a fresh teacher each (same noise stream)
    vec_s = []
    vec = None
    for _ in range(max(1, int(repeat))):
        vt = VectorisedTeacher()
        t0 = time.perf_counter()
        cur = [vt.decide_arrays(sc) for sc in states]
        vec_s.append(time.perf_counter() - t0)
        vec = vec or (cur, vt)
    vec_total = min(vec_s)
    out = {"scenario": scenario, "density": density, "num_envs": num_envs, "steps": steps,
           "episodes": episodes, "cav_decisions": int(sum(int(d.valid.sum()) for d in vec[0])),
           "vectorised_s_per_episode": vec_total / episodes,
           "vectorised_ms_per_step": 1e3 * vec_total / steps,
           "vectorised_safety_share": vec[1].counters["safety_s"] / max(vec[1].counters["decide_s"], 1e-12),
           "drive_s": t_drive}
    if reference:
        ref = Teacher({"model": "ldpd_expert/v1"})
        vt = VectorisedTeacher()
        idx = list(range(0, steps, max(1, int(ref_every))))
        t_ref = 0.0
        mism = 0
        for k in range(steps):
            if k % max(1, int(ref_every)):
                continue
            # the same noise stream for both: one teacher each, asked about the same steps
            t0 = time.perf_counter()
            ds = [ref.decide(s) for s in states[k]]
            t_ref += time.perf_counter() - t0
            dv = vt.decide_batch(states[k])
            mism += sum(int(not (np.array_equal(a.action, b.action) and np.array_equal(a.probs, b.probs)))
                        for a, b in zip(ds, dv))
        ref_total = t_ref * steps / len(idx)
        out.update({"reference_s_per_episode": ref_total / episodes,
                    "reference_ms_per_step": 1e3 * ref_total / steps,
                    "ratio": ref_total / vec_total, "reference_steps_timed": len(idx),
                    "reference_env_decisions_mismatched": mism,
                    "reference_safety_share": ref.counters["safety_s"] / max(ref.counters["decide_s"], 1e-12)})
    if not quiet:
        print(f"teacher time per taught episode, scenario {scenario} {density}, num_envs={num_envs}, "
              f"{steps} steps ({episodes:g} episodes, {out['cav_decisions']} CAV decisions)")
        if reference:
            print(f"  reference Teacher.decide per env (litellm ReAct + SafetyChecker): "
                  f"{out['reference_s_per_episode']:.3f} s/episode ({out['reference_ms_per_step']:.1f} ms/step"
                  f", {out['reference_steps_timed']} steps timed)")
        print(f"  vectorised (VectorisedTeacher.decide_arrays):                     "
              f"{out['vectorised_s_per_episode']:.4f} s/episode ({out['vectorised_ms_per_step']:.2f} ms/step, "
              f"{100 * out['vectorised_safety_share']:.0f}% Safety Checker)")
        if reference:
            print(f"  ratio: {out['ratio']:.1f}x; env-decisions that differ: "
                  f"{out['reference_env_decisions_mismatched']}")
    return out


def bench_population(K: int = 12, scenario: int = 2, density: str = "hard", num_envs: int = 8,
                     steps: int = 50, quiet: bool = False) -> dict:
    """Teacher time per taught episode for K runs' teachers (seeds 0..K-1, same settings):
    asked one after the other, as each run alone would be, against one batch of all K runs'
    envs (``decide_groups``, what ``TeacherTransform`` does in a population), on the same
    states (K expert-driven batches of ``num_envs`` envs)."""
    from ldpd.teacher.vectorised import decide_groups, stack_scenes

    runs = [drive_states(scenario, density, num_envs, steps, seed=k) for k in range(K)]
    episodes = K * num_envs * steps / 100.0
    ts = [VectorisedTeacher(seed=k) for k in range(K)]
    t0 = time.perf_counter()
    for step in range(steps):
        for k in range(K):
            ts[k].decide_arrays(runs[k][step])
    separate = time.perf_counter() - t0
    ts = [VectorisedTeacher(seed=k) for k in range(K)]
    t0 = time.perf_counter()
    for step in range(steps):
        decide_groups(ts, stack_scenes([sc for k in range(K) for sc in runs[k][step]]),
                      [num_envs] * K)
    together = time.perf_counter() - t0
    out = {"K": K, "separate_s_per_episode": separate / episodes,
           "together_s_per_episode": together / episodes, "ratio": separate / together}
    if not quiet:
        print(f"population of {K} LDPD runs, scenario {scenario} {density}, {num_envs} envs each: "
              f"teacher {out['separate_s_per_episode']:.3f} s/episode asked run by run, "
              f"{out['together_s_per_episode']:.3f} in one batch ({out['ratio']:.2f}x)")
    return out


def bench_scene_batch(scenario: int = 1, density: str = "easy", num_envs: int = 24,
                      steps: int = 60, quiet: bool = False) -> dict:
    """The teacher transform's two ways into the vectorised expert, on the same states of one
    ``BatchedMergeEnv`` (``num_envs``: a 3-run population's 8 envs each): a Scene per env,
    stacked (``stack_scenes(env.scenes())``, then one ``TeacherDecision`` per env), against
    ``scene_batch(env)`` from the env's arrays and the ``BatchDecision`` rows (what
    ``TeacherTransform`` does now). Times the labelling only, not the env's step."""
    from ldpd.teacher.vectorised import decide_groups, scene_batch, stack_scenes

    old, new = VectorisedTeacher(), VectorisedTeacher()  # the same noise stream each
    t = {"old": 0.0, "new": 0.0}
    same = []

    def visit(env):
        t0 = time.perf_counter()
        ds = decide_groups([old], stack_scenes(env.scenes()), [num_envs]).decisions()
        t1 = time.perf_counter()
        d = decide_groups([new], scene_batch(env), [num_envs]).rows(slice(None))
        t2 = time.perf_counter()
        t["old"], t["new"] = t["old"] + t1 - t0, t["new"] + t2 - t1
        same.append(all(np.array_equal(a.action, d.action[b]) and np.array_equal(a.probs, d.probs[b])
                        for b, a in enumerate(ds)))

    drive_states(scenario, density, num_envs, steps, visit=visit)
    t_old, t_new, same = t["old"], t["new"], all(same)
    episodes = num_envs * steps / 100.0
    out = {"scenes_s_per_episode": t_old / episodes, "arrays_s_per_episode": t_new / episodes,
           "ratio": t_old / t_new, "same": bool(same)}
    if not quiet:
        print(f"teacher labels, scenario {scenario} {density}, {num_envs} envs, {steps} steps: "
              f"{1e3 * out['scenes_s_per_episode']:.1f} ms/episode through Scenes, "
              f"{1e3 * out['arrays_s_per_episode']:.1f} from the env's arrays "
              f"({out['ratio']:.2f}x; decisions the same: {out['same']})")
    return out


@section("teacher")
def bench_teacher(args) -> None:
    from ldpd.sim import cframe

    steps = max(20, min(100, args.steps // 15))
    if cframe.load() is not None:  # the same teacher with the array code's frame, for the ratio
        with cframe.array_code():
            slow = bench_vectorised(steps=steps, repeat=1, reference=False, quiet=True)
        fast = bench_vectorised(steps=steps, repeat=1, reference=False, quiet=True)
        print(f"vectorised teacher, scenario 2 hard, 8 envs: "
              f"{slow['vectorised_s_per_episode']:.4f} s/episode with the array code's frame, "
              f"{fast['vectorised_s_per_episode']:.4f} with the C frame "
              f"({slow['vectorised_s_per_episode'] / fast['vectorised_s_per_episode']:.1f}x)")
    bench_vectorised(steps=steps, repeat=1)
    bench_scene_batch(steps=steps)
    for K in (3, 12):
        bench_population(K, steps=max(20, min(50, args.steps // 30)))
