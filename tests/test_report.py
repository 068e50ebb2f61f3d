"""ldpd.report: the paper's tables from run directories, mean and 95% interval over seeds."""

import csv
import json
import subprocess
import sys

import pytest
import yaml

from ldpd.report import mean_ci, report


def _run(root, name, method, seed, reward, success, scenario=1, density="easy", curve=None,
         **cfg_extra):
    d = root / name
    d.mkdir(parents=True)
    cfg = {"algo": {"name": method}, "scenario": scenario, "density": density, "seed": seed,
           "env": {"num_envs": 8, "speed_limit": 30.0, "remove_exited": False}, "train": {"update_schedule": "batch"},
           # every config since the sixth session says how it evaluated; one without the key
           # played the argmax (ldpd.legacy)
           "eval": {"deterministic": False},
           "teaching": {"execute": "teacher"}, **cfg_extra}
    (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    (d / "eval.json").write_text(json.dumps({
        "algo": method, "scenario": scenario, "density": density, "seed": seed, "episodes": 30,
        "reward": reward, "collision_rate": 1 - success, "success_rate": success,
        "avg_speed": 20.0, "avg_pet": 5.0}))
    with (d / "metrics.csv").open("w") as f:
        w = csv.writer(f)
        w.writerow(["episode", "eval_reward", "success_rate"])
        for ep, r in (curve or [(0, -50.0), (4000, reward), (20000, reward)]):
            w.writerow([ep, r, success])
    return d


def test_mean_and_95_interval_over_seeds():
    m, ci, n = mean_ci([10.0, 20.0, 30.0])
    assert (m, n) == (20.0, 3) and ci == pytest.approx(4.303 * 10.0 / 3 ** 0.5)
    assert mean_ci([5.0])[2] == 1 and mean_ci([])[2] == 0


def test_report_tables_cells_next_to_the_paper(tmp_path):
    for s, r in ((0, 10.0), (2000, 20.0), (2021, 30.0)):
        d = _run(tmp_path / "runs", f"maa2c_{s}", "maa2c", s, r, 0.9)
        # its final checkpoint on held-out seeds (experiments/eval_again.py --held-out N):
        # the most seeds count
        (d / "eval_heldout_300.json").write_text(json.dumps({"reward": r + 2, "seed": s}))
        (d / "eval_heldout_30.json").write_text(json.dumps({"reward": -99.0, "seed": s}))
        _run(tmp_path / "runs", f"ldpd_{s}", "ldpd", s, r + 50, 1.0)
    _run(tmp_path / "runs", "ldpd_student", "ldpd", 0, 99.0, 1.0,
         teaching={"execute": "student"})
    _run(tmp_path / "runs", "zz_maa2c_0_again", "maa2c", 0, 1000.0, 0.0)  # a repeat of seed 0
    # another env (HVs held to 20 m/s and vehicles leaving at the road's end: a config from
    # before env.speed_limit and env.remove_exited, which had the env's own defaults) is another
    # row, never pooled with the default's
    _run(tmp_path / "runs", "maa2c_limit20", "maa2c", 0, 55.0, 1.0, env={"num_envs": 8})
    # ... but such a config with env.overrides of today's defaults ran in today's default env:
    # the same method, so its seed 0 is a repeat
    _run(tmp_path / "runs", "maa2c_lineage_0", "maa2c", 0, 77.0, 1.0,
         env={"num_envs": 8, "overrides": {"speed_limit": 30, "remove_exited": False}})
    # one env: the paper's own schedule, whatever train.update_schedule says, a row of its own
    _run(tmp_path / "runs", "maa2c_one_env", "maa2c", 0, 44.0, 1.0,
         env={"num_envs": 1, "speed_limit": 30.0, "remove_exited": False},
         train={"update_schedule": "episode", "episodes": 20000})
    # a shorter budget next to the paper's: its own row, not a repeat of seed 0
    _run(tmp_path / "runs", "maa2c_quarter", "maa2c", 0, 33.0, 1.0,
         train={"update_schedule": "batch", "episodes": 5000})
    # the lineage's reward and masking switches: a row of their own
    _run(tmp_path / "runs", "maa2c_global", "maa2c", 0, 66.0, 1.0,
         algo={"name": "maa2c", "reward_type": "global", "action_masking": False})
    # evaluated with argmax actions (every run before the lineage's sampled default): another
    # row, never pooled
    _run(tmp_path / "runs", "maa2c_argmax", "maa2c", 2000, 88.0, 1.0,
         eval={"deterministic": True})
    ev = tmp_path / "runs" / "expert_s1_easy"
    ev.mkdir()
    (ev / "eval.json").write_text(json.dumps({"algo": "driver_expert", "scenario": 1,
                                              "density": "easy", "seed": 0, "reward": 40.0,
                                              "success_rate": 0.96, "collision_rate": 0.04}))
    fast = tmp_path / "runs" / "expert_fast_s1_easy"  # the expert in another env: its own row
    fast.mkdir()
    (fast / "eval.json").write_text(json.dumps({"algo": "driver_expert", "scenario": 1,
                                                "density": "easy", "seed": 0, "reward": 62.0,
                                                "success_rate": 0.5, "collision_rate": 0.0}))
    (fast / "config.yaml").write_text(yaml.safe_dump({"env": {"overrides": {
                                                          "speed_limit": 30, "remove_exited": False}},
                                                      "teacher": {"expert": {"time_gap": 0.6}}}))
    out = tmp_path / "report"
    path = report([tmp_path / "runs"], out)
    text = path.read_text()
    # Table II, MAA2C scenario 1 easy: mean 20, t(2) interval 24.84, 3 seeds, the paper's 67.52
    assert "| easy | maa2c | 20.00 ± 24.84 (n=3) / 67.52 | missing / 53.03 |" in text
    assert "zz_maa2c_0_again (repeats" in text and "maa2c_lineage_0 (repeats" in text
    assert "2 repeats of a run (not counted)" in text
    assert "| easy | Ours (ldpd) | 70.00 ± 24.84 (n=3) / 80.44 |" in text
    assert "ldpd[teaching.execute=student] | 99.00 (n=1) / 80.44" in text  # a variant row
    assert "maa2c[env.speed_limit=20.0,env.remove_exited=True] | 55.00 (n=1) / 67.52" in text
    assert "maa2c[env.num_envs=1] | 44.00 (n=1) / 67.52" in text
    assert "maa2c[train.episodes=5000] | 33.00 (n=1) / 67.52" in text
    assert ("maa2c[algo.reward_type=global,algo.action_masking=False] | 66.00 (n=1) / 67.52"
            in text)
    assert "maa2c[eval.deterministic=True] | 88.00 (n=1) / 67.52" in text
    # the main tables hold today's protocol (LDPD with its teaching settings too); the rest is
    # in the same tables under "Every run"
    main, every = text.split("## Every run: all protocols and variants")
    main = main.split("## Every run of a cell")[0]  # the tables, not the variants' figures
    assert "ldpd[teaching.execute=student] | 99.00 (n=1) / 80.44" in main
    assert "driver=expert[teacher.expert.time_gap=0.6]" in main  # the expert's settings, today's env
    for other in ("maa2c[env.speed_limit=20.0", "maa2c[env.num_envs=1]", "maa2c[train.episodes=5000]",
                  "maa2c[algo.reward_type=global", "maa2c[eval.deterministic=True]"):
        assert other not in main and other in every, other
    assert "| 1 | Teacher (driver=expert) | 96% (n=1) / 98% | missing / 82% |" in text
    assert ("| 1 | Teacher (driver=expert[teacher.expert.time_gap=0.6]) | "
            "50% (n=1) / 98% |") in text
    assert "| 1 | Students (ldpd) | 100% ± 0 (n=3) / 100% |" in text
    assert "| 1 | Ours: LDPD students (ldpd[teaching.execute=student]) | 100% (n=1) / 100% |" in text
    rows = list(csv.DictReader((out / "table2.csv").open()))
    cell = [r for r in rows if r["method"] == "maa2c" and r["scenario"] == "1"
            and r["density"] == "easy" and r["metric"] == "reward"][0]
    assert float(cell["mean"]) == 20.0 and cell["n"] == "3" and float(cell["paper"]) == 67.52
    missing = [r for r in rows if r["method"] == "mappo" and r["metric"] == "reward"]
    assert all(r["n"] == "0" and r["mean"] == "nan" for r in missing)  # missing, never 0
    # early exploration: episodes 0-4 000 of the curve, (-50 + r) / 2 per seed
    # then the last 4 000 episodes (r), the 30-seed final (r), the held-out final (r + 2)
    assert ("| 1 | easy | maa2c | -15.00 ± 12.42 (n=3) | 20.00 ± 24.84 (n=3) | "
            "20.00 ± 24.84 (n=3) | 22.00 ± 24.84 (n=3), 300 seeds | 90% ± 0 (n=3) |") in text
    assert "| 1 | easy | ldpd | 10.00 ± 12.42 (n=3) | 70.00 ± 24.84 (n=3) | 70.00 ± 24.84 (n=3) |  |" in text
    early = list(csv.DictReader((out / "early.csv").open()))
    held = [r for r in early if r["method"] == "maa2c" and r["density"] == "easy"][0]
    assert float(held["heldout_mean"]) == 22.0 and held["heldout_n"] == "3"
    for png in ("fig4_reward.png", "fig4_success.png"):
        assert (out / png).stat().st_size > 10_000
    assert not (out / "fig4_entropy.png").exists()  # no metrics.csv here has the column
    # every run of a cell, one panel per protocol, where a cell has more than one method
    assert (out / "curves_s1_easy_reward.png").stat().st_size > 10_000
    assert "![curves_s1_easy_reward](curves_s1_easy_reward.png)" in text
    # Fig. 4 draws only its protocol's runs: one no run has draws nothing
    from ldpd.report import curves, load_runs
    assert curves(load_runs([tmp_path / "runs"]), tmp_path, protocol="env.num_envs=9") is None
    assert curves(load_runs([tmp_path / "runs"]), tmp_path, protocol="env.num_envs=1") is not None


def test_fig4_draws_todays_protocol_and_variants_apart():
    from ldpd.report import fig4_protocol, in_fig4, split_method

    assert in_fig4("maa2c") and in_fig4("ldpd[teaching.execute=student,teacher.expert.time_gap=0.6]")
    assert not in_fig4("maa2c[env.remove_exited=True]")  # another protocol
    assert not in_fig4("maa2c[algo.reward_type=global]")  # a baseline switch: a variant
    assert not in_fig4("ldpd[teaching.execute=student,eval.deterministic=True]")
    assert not in_fig4("maa2c (evaluated with env.remove_exited=False)")
    assert split_method("maa2c[env.speed_limit=20.0,algo.reward_type=global,train.episodes=5000]") \
        == ("maa2c[algo.reward_type=global]", "env.speed_limit=20.0,train.episodes=5000")
    assert split_method("ldpd") == ("ldpd", "")
    # a list value keeps its commas (an env.overrides list): items split only before a key
    assert split_method("maa2c[env.lanes=[1,2],algo.reward_type=global]") \
        == ("maa2c[algo.reward_type=global]", "env.lanes=[1,2]")
    assert in_fig4("ldpd[safety.weights=[1,1,0.5],teaching.execute=student]")
    # a report of runs that all share another protocol (one smoke reproduction) draws theirs
    smoke = [{"method": "ldpd[teaching.episodes=3,env.num_envs=2]"}, {"method": "maa2c[env.num_envs=2]"}]
    assert fig4_protocol(smoke) == "env.num_envs=2"
    assert fig4_protocol(smoke + [{"method": "maa2c"}]) == ""
    assert in_fig4(smoke[0]["method"], "env.num_envs=2") and not in_fig4(smoke[0]["method"])


def test_ablations_at_a_shorter_budget_sit_next_to_todays_first_episodes(tmp_path):
    """An ablation arm (5 000 episodes, lambda0 = 1) is compared with the same cell's
    paper-budget runs over their first 5 000 episodes: window means per seed, then the
    mean and 95% interval over seeds."""
    from ldpd.report import ablations, load_runs

    hard = {"density": "hard", "train": {"update_schedule": "batch", "episodes": 20000}}
    for k, s in enumerate((0, 2000, 2021)):
        # control: points at 0, 2 000, 4 000, 5 000 (in the window) and 6 000, 20 000 (not)
        _run(tmp_path / "runs", f"ldpd_{s}", "ldpd", s, 30.0, 0.9, **hard,
             teaching={"execute": "student"}, curve=[(0, -50.0), (2000, -20.0 + k), (4000, 0.0), (5000, 10.0), (6000, 99.0),
                    (20000, 30.0)])
        _run(tmp_path / "runs", f"maa2c_{s}", "maa2c", s, 5.0, 0.5, **hard,
             curve=[(0, -50.0), (2000, -40.0), (4000, -30.0), (5000, -10.0), (20000, 5.0)])
        _run(tmp_path / "runs", f"lambda1_{s}", "ldpd", s, 12.0, 0.7, density="hard",
             train={"update_schedule": "batch", "episodes": 5000},
             teaching={"execute": "student", "lambda0": 1.0},
             curve=[(0, -50.0), (2000, -30.0), (4000, -10.0), (5000, 12.0)])
        # the same arm carried on to 20 000 episodes: its first 5 000 are the arm's, no control
        _run(tmp_path / "runs", f"lambda1_extended_{s}", "ldpd", s, 20.0, 0.8, **hard,
             teaching={"execute": "student", "lambda0": 1.0},
             curve=[(0, -50.0), (2000, -30.0), (4000, -10.0), (5000, 12.0), (20000, 20.0)])
    from ldpd.report import ablation_sets
    (a,) = ablation_sets(load_runs([tmp_path / "runs"]))
    # the controls are drawn only up to the arms' budget: the 6 000 and 20 000 points are cut
    assert {max(float(row["episode"]) for row in r["curve"]) for r in a["controls"]} == {5000.0}
    lines, rows = ablations(load_runs([tmp_path / "runs"]), tmp_path)
    by = {(r["method"], r["group"]): r for r in rows}
    # the settings every LDPD run shares are named once, each label says what its arm changed
    assert set(by) == {("ldpd[teaching.lambda0=1.0]", "ablation"),
                       ("ldpd (shared settings, defaults otherwise)", "control"), ("maa2c", "control")}
    assert "Every `ldpd` row also has `teaching.execute=student`." in lines
    ctrl = by[("ldpd (shared settings, defaults otherwise)", "control")]
    assert ctrl["full_method"] == "ldpd[teaching.execute=student]"
    # 0-2 000: points 0 and 2 000 -> seeds -35, -34.5, -34; 2 000-4 000: the 4 000 point only
    assert ctrl["reward_0_2000_mean"] == pytest.approx(-34.5)
    assert ctrl["reward_0_2000_ci95"] == pytest.approx(4.303 * 0.5 / 3 ** 0.5)
    assert ctrl["reward_2000_4000_mean"] == 0.0
    assert ctrl["reward_4000_5000_mean"] == 10.0  # the 6 000 point is past the budget
    arm = by[("ldpd[teaching.lambda0=1.0]", "ablation")]
    assert arm["reward_0_4000_mean"] == pytest.approx(-30.0) and arm["budget"] == 5000
    assert by[("maa2c", "control")]["reward_0_4000_mean"] == pytest.approx(-40.0)
    assert lines[0] == "### Scenario 1, hard: episodes 0-5 000"
    assert (tmp_path / "ablation_s1_hard_5000_reward.png").stat().st_size > 0
    # a cell with no run at a shorter budget has no ablation section
    assert ablations(load_runs([tmp_path / "runs" / "ldpd_0"]), tmp_path) == ([], [])


def test_re_evaluation_is_its_own_row_without_a_curve(tmp_path):
    # experiments/eval_again.py: an argmax run's final checkpoint again with sampled actions
    # (today's default), written beside its eval.json; the run counts once in each row
    for s, r in ((0, 10.0), (2000, 20.0), (2021, 30.0)):
        d = _run(tmp_path / "runs", f"ldpd_{s}", "ldpd", s, r, 0.9, eval={"deterministic": True})
        (d / "eval_sampled.json").write_text(json.dumps({
            "algo": "ldpd", "scenario": 1, "density": "easy", "seed": s, "deterministic": False,
            "reward": r + 60, "collision_rate": 0.0, "success_rate": 1.0, "avg_speed": 25.0,
            "avg_pet": 6.0}))
    text = report([tmp_path / "runs"], tmp_path / "report").read_text()
    assert "| easy | Ours (ldpd) | 80.00 ± 24.84 (n=3) / 80.44 |" in text
    assert "ldpd[eval.deterministic=True] | 20.00 ± 24.84 (n=3) / 80.44" in text
    assert "0 repeats of a run" in text
    # early exploration comes from the interval evaluations, which were not redone
    assert "3 run directories: 3 training runs (3 evaluations again" in text
    assert ("| 1 | easy | ldpd[eval.deterministic=True] | -15.00 ± 12.42 (n=3) | "
            "20.00 ± 24.84 (n=3) |") in text
    assert "| 1 | easy | ldpd | missing | missing | 80.00 ± 24.84 (n=3) |" in text
    # and the other way round: a sampled run evaluated again with argmax actions
    d = _run(tmp_path / "more", "maa2c_0", "maa2c", 0, 40.0, 1.0, eval={"deterministic": False})
    (d / "eval_argmax.json").write_text(json.dumps({
        "algo": "maa2c", "scenario": 1, "density": "easy", "seed": 0, "deterministic": True,
        "reward": 5.0, "collision_rate": 0.5, "success_rate": 0.5}))
    text = report([tmp_path / "more"], tmp_path / "report2").read_text()
    assert "| easy | maa2c | 40.00 (n=1) / 67.52 |" in text
    assert "| easy | maa2c[eval.deterministic=True] | 5.00 (n=1) / 67.52 |" in text


def _cross(root, name, method, trained, applied, seed, reward, collision):
    """An ``ldpd.evaluate checkpoint=... density=APPLIED`` directory of a run trained on
    ``trained`` (its eval.json names the training's method, as evaluate writes it)."""
    d = root / name
    d.mkdir(parents=True)
    (d / "eval.json").write_text(json.dumps({
        "algo": "ldpd", "scenario": 1, "density": applied, "seed": seed, "reward": reward,
        "collision_rate": collision, "success_rate": 1 - collision,
        "trained_on": {"scenario": 1, "density": trained, "seed": seed, "method": method}}))


def test_table4_cross_density_cells_per_ldpd_variant(tmp_path):
    runs = tmp_path / "runs"
    for s, r in ((0, 50.0), (2000, 60.0), (2021, 70.0)):
        _cross(runs, f"h2e_{s}", "ldpd", "hard", "easy", s, r, 0.1)
        _cross(runs, f"h2e_kl_{s}", "ldpd[teaching.extra_steps=kl]", "hard", "easy", s, r + 1, 0.0)
    _cross(runs, "h2m_kl_0", "ldpd[teaching.extra_steps=kl]", "hard", "medium", 0, 40.0, 0.2)
    _cross(runs, "maa2c_h2e", "maa2c", "hard", "easy", 0, 99.0, 0.0)  # not LDPD: not in it
    out = tmp_path / "report"
    text = report([runs], out).read_text()
    assert ("| Ours (ldpd) | hard | easy | 60.00 ± 24.84 (n=3) / 62.66 | missing / 46.18 | "
            "0.10 ± 0.00 (n=3) / 0.02 | missing / 0.13 |") in text
    assert "| Ours (ldpd) | hard | medium | missing / 51.16 |" in text
    assert ("| ldpd[teaching.extra_steps=kl] | hard | easy | 61.00 ± 24.84 (n=3) / 62.66 |"
            in text)
    assert "| ldpd[teaching.extra_steps=kl] | hard | medium | 40.00 (n=1) / 51.16 |" in text
    assert "99.00" not in text.split("## Tables IV-V")[1].split("##")[0]
    # with only a variant's tests, the paper's rows are that variant's: no all-missing LDPD rows
    only_kl = tmp_path / "only_kl"
    _cross(only_kl, "h2m_kl_0", "ldpd[teaching.extra_steps=kl]", "hard", "medium", 0, 40.0, 0.2)
    kl_table4 = report([only_kl], tmp_path / "kl").read_text().split("## Tables IV-V")[1]
    assert "| Ours (ldpd) |" not in kl_table4.split("##")[0]
    assert "| ldpd[teaching.extra_steps=kl] | medium | easy | missing / 69.31 |" in kl_table4
    rows = list(csv.DictReader((out / "table4.csv").open()))
    cell = [r for r in rows if r["method"] == "ldpd" and r["trained"] == "hard"
            and r["applied"] == "easy" and r["scenario"] == "1" and r["metric"] == "reward"][0]
    assert float(cell["mean"]) == 60.0 and cell["n"] == "3" and float(cell["paper"]) == 62.66


def test_report_cli_bad_path_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "ldpd.report", str(tmp_path / "nope"),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2 and "nope" in r.stderr and "Traceback" not in r.stderr


def test_a_checkpoint_in_the_lineages_episode_is_named_apart(tmp_path):
    # experiments/eval_again.py --set env.remove_exited=false: runs whose vehicles left at the
    # road's end (configs from before env.remove_exited), scored again in the lineage's episode:
    # a row of its own, next to neither the run's own row nor a run trained in that episode
    for s, r in ((0, 50.0), (2000, 52.0), (2021, 54.0)):
        d = _run(tmp_path / "runs", f"maa2c_{s}", "maa2c", s, r, 0.9, env={"num_envs": 8,
                                                                          "speed_limit": 30.0})
        (d / "eval_again_remove_exited_false.json").write_text(json.dumps({
            "algo": "maa2c", "scenario": 1, "density": "easy", "seed": s, "deterministic": False,
            "remove_exited": False, "reward": r + 6, "collision_rate": 0.0, "success_rate": 1.0,
            "avg_speed": 23.0, "avg_pet": 2.0}))
    _run(tmp_path / "runs", "maa2c_lineage_end_0", "maa2c", 0, 70.0, 1.0)
    text = report([tmp_path / "runs"], tmp_path / "report").read_text()
    assert "| easy | maa2c[env.remove_exited=True] | 52.00 ± 4.97 (n=3) / 67.52 |" in text
    assert ("| easy | maa2c[env.remove_exited=True] (evaluated with env.remove_exited=False) | "
            "58.00 ± 4.97 (n=3) / 67.52 |") in text
    assert "| easy | maa2c | 70.00 (n=1) / 67.52 |" in text


def test_dilu_rows_per_env_and_model(tmp_path):
    # the DiLu-style driver in Table I: a row per env variant and model (an evaluation made
    # before env.remove_exited is [env.remove_exited=True], next to one in today's env)
    for name, cfg, success in (("dilu_old", {"env": {"speed_limit": 30.0}}, 0.9),
                               ("dilu_new", {"env": {"speed_limit": 30.0,
                                                     "remove_exited": False}}, 1.0)):
        d = tmp_path / "runs" / name
        d.mkdir(parents=True)
        (d / "eval.json").write_text(json.dumps({
            "algo": "driver_dilu", "scenario": 1, "density": "easy", "seed": 0,
            "model": "ldpd_expert/v1", "reward": 50.0, "success_rate": success,
            "collision_rate": 1 - success}))
        (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    text = report([tmp_path / "runs"], tmp_path / "report").read_text()
    assert ("| 1 | DiLu-style (driver=dilu[env.remove_exited=True], ldpd_expert/v1) | "
            "90% (n=1) / 96% |") in text
    assert "| 1 | DiLu-style (driver=dilu, ldpd_expert/v1) | 100% (n=1) / 96% |" in text


def test_a_config_from_before_a_key_is_labelled_by_what_it_ran_with():
    from ldpd.report import method_name

    today = {"algo": {"name": "maa2c"}, "env": {"num_envs": 8, "speed_limit": 30.0,
                                                "remove_exited": False},
             "train": {"update_schedule": "batch"}, "eval": {"deterministic": False}}
    assert method_name(today) == "maa2c"
    old = {"algo": {"name": "maa2c"}, "env": {"num_envs": 8}}  # before all three keys
    assert method_name(old) == ("maa2c[env.speed_limit=20.0,env.remove_exited=True,"
                                "eval.deterministic=True]")


def test_marl_cavs_counts_given_one_by_one_are_the_lineage_traffic():
    """A run trained with env.traffic=lineage and one from before that key trained with the
    same counts as env.overrides (s1 easy: cav_range [1, 3], hv_range [1, 3]) are one method;
    other counts, or these counts on another density, stay overrides of their own."""
    from ldpd.report import method_name

    env = {"num_envs": 8, "speed_limit": 30.0, "remove_exited": False}
    run = {"algo": {"name": "maa2c"}, "density": "easy", "train": {"update_schedule": "batch"},
           "eval": {"deterministic": False}}
    counts = {"cav_range": [1, 3], "hv_range": [1, 3]}
    assert method_name({**run, "env": {**env, "traffic": "lineage"}}) == "maa2c[env.traffic=lineage]"
    assert method_name({**run, "env": {**env, "overrides": counts}}) == "maa2c[env.traffic=lineage]"
    hard = {**run, "density": "hard", "env": {**env, "overrides": {"cav_range": [4, 6],
                                                                   "hv_range": [3, 5]}}}
    assert method_name(hard) == "maa2c[env.traffic=lineage]"
    assert method_name({**run, "density": "medium", "env": {**env, "overrides": counts}}) == \
        "maa2c[env.cav_range=[1, 3],env.hv_range=[1, 3]]"
    assert method_name({**run, "env": {**env, "overrides": {**counts, "hv_range": [1, 1]}}}) == \
        "maa2c[env.cav_range=[1, 3],env.hv_range=[1, 1]]"


def test_an_algorithms_own_hyperparameter_makes_a_row_of_its_own(tmp_path):
    # MAPPO with one epoch a batch is not a seed of the default MAPPO (4 epochs): before, the
    # first in path order was kept and the other counted as its repeat
    for s, r in ((0, -40.0), (2000, -37.0), (2021, 14.0)):
        _run(tmp_path / "runs", f"mappo_{s}", "mappo", s, r, 0.1, density="medium",
             algo={"name": "mappo", "epochs": 4, "lr": 5e-4})
        _run(tmp_path / "runs", f"mappo_epochs1_{s}", "mappo", s, r + 60, 0.8, density="medium",
             algo={"name": "mappo", "epochs": 1, "lr": 5e-4})
    # a nested key (K-FAC's learning rate) names its full path
    _run(tmp_path / "runs", "maacktr_0", "maacktr", 0, 5.0, 0.5,
         algo={"name": "maacktr", "kfac": {"lr": 0.1}})
    from ldpd.report import method_name

    today = {"env": {"num_envs": 8, "speed_limit": 30.0, "remove_exited": False},
             "train": {"update_schedule": "batch"}, "eval": {"deterministic": False}}
    assert method_name({**today, "algo": {"name": "mappo", "epochs": 4}}) == "mappo"
    assert method_name({**today, "algo": {"name": "maacktr", "kfac": {"lr": 0.1}}}) == \
        "maacktr[algo.kfac.lr=0.1]"
    text = report([tmp_path / "runs"], tmp_path / "report").read_text()
    assert "| medium | mappo | -21.00 ± " in text  # the default's seeds only: (-40-37+14)/3
    assert "| medium | mappo[algo.epochs=1] | 39.00 ± " in text
    assert "0 repeats of a run" in text  # none of the six is counted as a repeat


def test_a_report_of_lineage_runs_only_is_in_their_protocol(tmp_path):
    """Runs all trained with env.traffic=lineage (and the teacher evaluated in the same counts)
    make a report in that protocol: its tables name each method by it, the paper's own row
    stands in only at a density with no run, and the teacher in those counts is Table III's."""
    env = {"num_envs": 8, "speed_limit": 30.0, "remove_exited": False, "traffic": "lineage"}
    for s, r in ((0, 60.0), (2000, 70.0), (2021, 80.0)):
        _run(tmp_path / "runs", f"maa2c_{s}", "maa2c", s, r, 0.9, env=env)
    d = tmp_path / "runs" / "expert_fast"
    d.mkdir()
    (d / "eval.json").write_text(json.dumps({
        "algo": "driver_expert", "scenario": 1, "density": "easy", "seed": 0, "reward": 79.7,
        "success_rate": 0.97, "collision_rate": 0.03}))
    (d / "config.yaml").write_text(yaml.safe_dump({"env": env}))
    text = report([tmp_path / "runs"], tmp_path / "report").read_text()
    assert "one protocol (env.traffic=lineage;" in text
    table2 = text.split("## Table II")[1].split("## Table III")[0]
    assert "| easy | maa2c[env.traffic=lineage] | 70.00 ± 24.84 (n=3) / 67.52 |" in table2
    assert "| easy | maa2c |" not in table2  # the variant's row carries the paper's number
    assert "| medium | maa2c | missing / 16.85 |" in table2
    table3 = text.split("## Table III")[1].split("## Tables IV-V")[0]
    assert "| 1 | Teacher (driver=expert[env.traffic=lineage]) | 97% (n=1) / 98% |" in table3
