"""The C simulation frame (ldpd.sim.cframe) against the array code: the same bits, frame by frame,
on real batched episodes of every scenario x density; and what happens without a compiler."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from ldpd.sim import cframe
from ldpd.sim import physics as P
from ldpd.sim.batched import BatchedMergeEnv


def _valid(rng, mask):
    g = rng.gumbel(size=mask.shape)
    return np.argmax(np.where(mask, g, -np.inf), axis=-1).astype(np.int64).reshape(-1)


def _differ(a: P.SimState, b: P.SimState) -> list[str]:
    return [n for n in P._ARRAYS
            if not np.array_equal(np.asarray(getattr(a, n)), np.asarray(getattr(b, n)),
                                  equal_nan=True)]


def test_the_c_frame_is_built_here():
    # CI's machine has gcc: the speed figures of docs/batched.md assume the C frame runs
    assert cframe.kernel() in ("auto", "c")
    assert cframe.load() is not None


def test_the_c_frame_gives_the_array_codes_bits():
    """Every scenario x density: random valid actions for 30 decisions of 3 envs that never end
    (crashed cars stay and pending impacts occur). The meta-actions and each of the 3 frames of
    a decision, applied by the array code and by the C frame to copies of the same state, give
    equal arrays."""
    impacts = {}
    for scenario in (1, 2):
        for density in ("easy", "medium", "hard"):
            cell = f"s{scenario} {density}"
            env = BatchedMergeEnv({"scenario": scenario, "density": density,
                                   "terminate_on": "never"},
                                  num_envs=3, seed=11 * scenario + len(density))
            rng = np.random.default_rng(scenario)
            compared = changes = impacts[cell] = 0
            for _ in range(30):
                a = _valid(rng, np.asarray(env.action_masks()))
                ref, st = env.st.copy(), env.st.copy()
                with cframe.array_code():
                    P._apply_actions_inplace(ref, a)
                P._apply_actions_inplace(st, a)
                assert _differ(ref, st) == [], cell
                for _ in range(ref.frames):
                    with cframe.array_code():
                        P._frame(ref, ref.dt)
                    P._frame(st, st.dt)
                    assert _differ(ref, st) == [], cell
                    compared += 1
                    impacts[cell] += int(ref.has_impact.any())
                    changes += int((ref.present & (ref.lane != ref.target_lane)).any())
                env.step_arrays(a.reshape(3, -1))
            assert compared == 90 and changes > 0, cell  # lane changes in every cell
    assert sum(v > 0 for v in impacts.values()) >= 4, impacts  # and collisions in most


def test_a_single_state_and_predict_agree():
    """B = 1 (the Safety Checker's predict() on one scene, tiled over candidate actions)."""
    env = BatchedMergeEnv({"scenario": 2, "density": "hard"}, num_envs=1, seed=3)
    for _ in range(5):
        env.step_arrays(np.zeros((1, env.n_agents), dtype=np.int64) + 1)
    st = env.st.block(0)
    acts = np.array([[0] * st.n_agents, [3] * st.n_agents, [4] * st.n_agents])
    with cframe.array_code():
        ref = P.predict(st, acts, 5)
    got = P.predict(st, acts, 5)
    for name in ("x", "y", "speed", "heading", "lane", "target_lane", "crashed", "present"):
        assert np.array_equal(getattr(ref, name), getattr(got, name)), name
    assert ref.x.shape == (6, 3, st.n)


def test_a_bad_kernel_setting_names_the_allowed_values(monkeypatch):
    monkeypatch.setenv("LDPD_SIM_KERNEL", "fortran")
    with pytest.raises(ValueError, match="LDPD_SIM_KERNEL='fortran': allowed values are auto, c, numpy"):
        cframe.kernel()


def _run(code: str, tmp_path, **env) -> subprocess.CompletedProcess:
    e = {**os.environ, "LDPD_CACHE_DIR": str(tmp_path / "cache"), **env}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e)


STEP = ("import numpy as np; from ldpd.sim.batched import BatchedMergeEnv; from ldpd.sim import cframe;"
        "env = BatchedMergeEnv({'scenario': 1, 'density': 'easy'}, num_envs=2, seed=0);"
        "[env.step_arrays(np.ones((2, env.n_agents), dtype=np.int64)) for _ in range(3)];"
        "print('x', round(float(env.st.x.sum()), 6), 'c', cframe.load() is not None)")


def test_without_a_compiler_the_array_code_runs_and_says_so(tmp_path):
    """No compiler (CC=false, an empty cache): one warning, the array code, the same numbers;
    LDPD_SIM_KERNEL=c then stops with the reason; LDPD_SIM_KERNEL=numpy does not compile."""
    built = _run(STEP, tmp_path)
    assert built.returncode == 0, built.stderr
    x_c = built.stdout.split()[1]
    assert built.stdout.split()[-1] == "True"
    none = _run(STEP, tmp_path / "none", CC="false", PATH="/nonexistent")
    assert none.returncode == 0, none.stderr
    assert none.stdout.split() == ["x", x_c, "c", "False"]
    assert "the C simulation frame is not available" in none.stderr
    assert "the numpy code runs" in none.stderr
    forced = _run(STEP, tmp_path / "forced", CC="false", PATH="/nonexistent",
                  LDPD_SIM_KERNEL="c")
    assert forced.returncode != 0
    assert "LDPD_SIM_KERNEL=c: the C simulation frame cannot be built" in forced.stderr
    off = _run(STEP, tmp_path / "off", LDPD_SIM_KERNEL="numpy")
    assert off.stdout.split() == ["x", x_c, "c", "False"]
    assert not (tmp_path / "off" / "cache").exists()



def test_a_bad_kernel_setting_stops_a_run_in_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "ldpd.run", "experiment=smoke",
                        f"hydra.run.dir={tmp_path}/run"], capture_output=True, text=True,
                       cwd=tmp_path, env={**os.environ, "LDPD_SIM_KERNEL": "fortran"})
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "LDPD_SIM_KERNEL='fortran': allowed values are auto, c, numpy" in r.stderr
    assert not (tmp_path / "run" / "metrics.csv").exists()


def test_arrays_held_elsewhere_keep_their_values():
    """The C frame writes in place only while nothing but the state holds its arrays: an array
    or a view kept by other code (a recorded trajectory) keeps the values it had, as with the
    array code's new arrays."""
    env = BatchedMergeEnv({"scenario": 2, "density": "hard"}, num_envs=2, seed=0)
    st = env.st.copy()
    P._frame(st, st.dt)
    held, view = st.x, st.speed.reshape(2, -1)
    before = held.copy(), view.copy()
    for _ in range(3):
        P._frame(st, st.dt)
    assert np.array_equal(held, before[0]) and np.array_equal(view, before[1])
    assert not np.array_equal(st.x, before[0])
    # and alone, the state's frames write into the same buffers
    del held, view
    P._frame(st, st.dt)
    ident = id(cframe._cache(st).buf[0])
    P._frame(st, st.dt)
    assert id(cframe._cache(st).buf[0]) == ident


def test_numpy_math_is_the_c_librarys():
    """On an AVX-512 CPU numpy's exp, power, arctan2... (SVML) differ from the C library's in the
    last bit for ~5% of inputs; ldpd turns that dispatch off, so the array code rounds as the C
    frame and highway-env's scalar code do."""
    import math

    from ldpd.native import libm_math

    x = np.random.default_rng(0).uniform(0.01, 3.0, 20_000)
    assert libm_math()
    for f, g in ((lambda a: np.power(a, 4.0), lambda v: math.pow(v, 4.0)), (np.exp, math.exp),
                 (np.log, math.log), (lambda a: np.arctan2(a, 1.3), lambda v: math.atan2(v, 1.3)),
                 (lambda a: np.arcsin(a / 3), lambda v: math.asin(v / 3))):
        assert np.array_equal(f(x), np.array([g(v) for v in x]))
