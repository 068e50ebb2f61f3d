"""The teacher: enhancer, tools (TTCP, levels, resolution, text protocol), planner through litellm
against the fake OpenAI server, the in-process expert provider, and Teacher.decide on MergeEnv."""

from __future__ import annotations

import json
import logging
import os

import numpy as np
import pytest

os.environ["LITELLM_LOCAL_MODEL_COST_MAP"] = "True"

from ldpd.envs.config import validate_config  # noqa: E402
from ldpd.envs.road import road_spec  # noqa: E402
from ldpd.envs.scene import CAV, HV, Scene  # noqa: E402
from ldpd.teacher import tools  # noqa: E402
from ldpd.teacher.enhancer import Enhancer, EnhancerConfig, danger_level, record_from_text, ttcp  # noqa: E402

from ldpd.vocab import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER  # noqa: E402,F401


# ------------------------------------------------------------------------------------------------
# constructed scenes
# ------------------------------------------------------------------------------------------------
def make_scene(scenario: int, vehicles: list[tuple], n_slots: int | None = None) -> Scene:
    """vehicles: (vid, kind, lane_id, x, speed[, target_lane_id]); CAVs get agent slots in order."""
    spec = road_spec(validate_config({"scenario": scenario}))
    ids = list(spec.lane_ids)
    ts = np.array([10.0, 15.0, 20.0, 25.0, 30.0])
    n = len(vehicles)
    lane = np.array([ids.index(v[2]) for v in vehicles])
    tlane = np.array([ids.index(v[5]) if len(v) > 5 else ids.index(v[2]) for v in vehicles])
    x = np.array([float(v[3]) for v in vehicles])
    y = np.array([float(spec.lanes[lane[i]].centre_y(x[i])) for i in range(n)])
    speed = np.array([float(v[4]) for v in vehicles])
    kind = np.array([v[1] for v in vehicles], dtype=np.int8)
    cav_rows = [i for i in range(n) if kind[i] == CAV]
    A = n_slots or len(cav_rows)
    agent_vehicle = np.full(A, -1, dtype=np.int64)
    agent_vehicle[: len(cav_rows)] = cav_rows
    sidx = np.where(kind == CAV, np.abs(speed[:, None] - ts[None]).argmin(1), -1)
    mask = np.ones((A, 5), dtype=bool)
    for s, r in enumerate(cav_rows):
        a, b, i = spec.lanes[lane[r]].index
        m = np.zeros(5, dtype=bool)
        m[IDLE] = True
        for j, act in ((i - 1, LANE_LEFT), (i + 1, LANE_RIGHT)):
            lid = f"{a}-{b}-{j}"
            if j >= 0 and lid in ids and not spec.lane(lid).forbidden:
                m[act] = True
        m[FASTER] = sidx[r] < 4
        m[SLOWER] = sidx[r] > 0
        mask[s] = m
    return Scene(
        road=spec, t=1.0, step=5, vid=np.array([v[0] for v in vehicles], dtype=np.int64), kind=kind,
        x=x, y=y, heading=np.zeros(n), speed=speed, length=np.full(n, 5.0), width=np.full(n, 2.0),
        lane=lane, target_lane=tlane, target_speed=np.where(kind == CAV, ts[np.maximum(sidx, 0)], speed),
        speed_index=sidx, crashed=np.zeros(n, dtype=bool), timer=np.zeros(n),
        agent_vehicle=agent_vehicle, action_mask=mask, target_speeds=ts,
    )


def scene_one() -> Scene:
    """Scenario 1. Ramp CAV #0 at x=220 (k-b-0), 10 m/s: 100 m to the conflict point x=320.
    Main HV #1 at 295, 20 m/s (25 m); main CAV #2 at 260, 20 m/s (60 m); main HV #3 at 190 (130 m:
    beyond 120 m); ramp HV #4 at 150 (j-k-0, behind CAV #0); HV #5 on the merge lane at 330."""
    return make_scene(1, [
        (0, CAV, "k-b-0", 220.0, 10.0),
        (1, HV, "a-b-0", 295.0, 20.0),
        (2, CAV, "a-b-0", 260.0, 20.0),
        (3, HV, "a-b-0", 190.0, 20.0),
        (4, HV, "j-k-0", 150.0, 20.0),
        (5, HV, "b-c-1", 330.0, 20.0),
    ])


# ------------------------------------------------------------------------------------------------
# TTCP and levels
# ------------------------------------------------------------------------------------------------
def test_ttcp_formula_hand_computed():
    # accelerate at 2 m/s^2 from 10 to 20 m/s: 5 s over 75 m, then 25 m at 20 m/s = 1.25 s
    assert ttcp(100, 10) == pytest.approx(6.25)
    # reached while still accelerating: t^2 + 10 t - 39 = 0 -> t = 3
    assert ttcp(39, 10) == pytest.approx(3.0)
    # at or above the limit: cruise at own speed
    assert ttcp(50, 25) == pytest.approx(2.0)
    assert ttcp(25, 20) == pytest.approx(1.25)
    # plain d / v
    assert ttcp(100, 10, model="constant") == pytest.approx(10.0)
    assert ttcp(0, 0) == 0.0
    assert ttcp(10, 0, model="constant") == float("inf")
    assert ttcp(16, 0) == pytest.approx(4.0)  # from standstill: 0.5 * 2 * t^2 = 16


@pytest.mark.parametrize("dt,level", [
    (0.0, "decelerate"), (2.0, "decelerate"), (2.01, "no_accelerate"), (5.0, "no_accelerate"),
    (5.01, "careful"), (8.0, "careful"), (8.01, "safe"), (100.0, "safe"), (-3.0, "no_accelerate"),
])
def test_danger_levels_at_boundaries(dt, level):
    assert danger_level(dt) == level


def test_conflict_check_on_constructed_scene_both_models():
    sc = scene_one()
    acc = tools.conflict_check(sc, 0)
    by = {c["vehicle_id"]: c for c in acc["conflicts"]}
    assert set(by) == {1, 2}  # HV #3 is 130 m from the point: not a conflict
    assert by[1]["conflict_point_x"] == 320.0
    assert by[1]["ttcp_ego"] == pytest.approx(6.25) and by[1]["ttcp_other"] == pytest.approx(1.25)
    assert by[1]["dttcp"] == pytest.approx(5.0) and by[1]["level"] == "no_accelerate"
    assert by[2]["ttcp_other"] == pytest.approx(3.0) and by[2]["dttcp"] == pytest.approx(3.25)
    assert by[2]["level"] == "no_accelerate" and by[2]["first"] == "other"
    assert acc["worst_level"] == "no_accelerate" and acc["model"] == "accelerate"
    const = tools.conflict_check(sc, 0, model="constant")
    byc = {c["vehicle_id"]: c for c in const["conflicts"]}
    assert byc[1]["ttcp_ego"] == pytest.approx(10.0)
    assert byc[1]["dttcp"] == pytest.approx(8.75) and byc[1]["level"] == "safe"
    assert byc[2]["dttcp"] == pytest.approx(7.0) and byc[2]["level"] == "careful"
    # the main-lane CAV sees the ramp CAV (point 320) and the HV on the merge lane (point = its x)
    main = {c["vehicle_id"]: c for c in tools.conflict_check(sc, 2)["conflicts"]}
    assert set(main) == {0, 5}  # ramp HV #4 is 170 m from the point
    assert main[5]["conflict_point_x"] == 330.0 and main[5]["d_other"] == 0.0
    assert main[5]["ttcp_ego"] == pytest.approx(3.5) and main[5]["dttcp"] == pytest.approx(3.5)
    assert main[0]["first"] == "ego"
    json.dumps(acc), json.dumps(const)
    # the same through the enhancer's config
    rec = Enhancer(EnhancerConfig(ttcp_model="constant")).enhance(sc)[0]
    assert {c.vehicle_id: c.level for c in rec.conflicts} == {1: "safe", 2: "careful"}
    with pytest.raises(ValueError):
        EnhancerConfig(ttcp_model="magic")


def test_enhancer_classification():
    sc = scene_one()
    recs = {r.vehicle_id: r for r in Enhancer().enhance(sc)}
    assert set(recs) == {0, 2}
    ramp, main = recs[0], recs[2]
    assert ramp.lane.id == "k-b-0" and ramp.role == "ramp" and ramp.adjacent == []
    assert [l.id for l in ramp.conflict_lanes] == ["a-b-0", "b-c-0"]
    assert ramp.front.vehicle_id == 5 and ramp.rear.vehicle_id == 4  # same physical lane (ramp chain)
    assert ramp.front.dx == 110.0 and ramp.front.gap == 105.0
    assert ramp.intention.desired_lane == "b-c-0" and ramp.intention.behaviour == "prepare to merge"
    assert main.lane.id == "a-b-0" and main.adjacent == []
    assert [l.id for l in main.conflict_lanes] == ["j-k-0", "k-b-0", "b-c-1"]
    assert main.front.vehicle_id == 1 and main.rear.vehicle_id == 3
    assert sorted(c.vehicle_id for c in main.conflicts) == [0, 5]
    assert main.intention.behaviour == "yield"  # HV #5 on the merge lane goes first
    assert ramp.available_actions == ["IDLE", "FASTER"]  # 10 m/s is the lowest target speed
    # text: concise, human-readable, with the machine-readable block; deterministic
    assert "on-ramp (converging) [k-b-0]" in ramp.text and "HV #5" in ramp.text
    block = record_from_text(ramp.text)
    assert block["vehicle_id"] == 0 and block["slot"] == 0 and block["lane"] == "k-b-0"
    assert Enhancer().enhance(sc)[0].text == ramp.text


def test_enhancer_adjacent_and_surrounding_scenario2():
    sc = make_scene(2, [
        (0, CAV, "b-c-1", 350.0, 20.0),  # right main lane in the merge zone
        (1, HV, "b-c-0", 380.0, 20.0),  # left lane, 30 m ahead: surrounding
        (2, HV, "a-b-0", 280.0, 25.0),  # left lane, 70 m behind: follower, not surrounding
        (3, HV, "b-c-2", 340.0, 15.0),  # merge lane beside: surrounding (right) and conflict
        (4, HV, "b-c-1", 400.0, 20.0),  # front
        (5, CAV, "b-c-2", 330.0, 20.0, "b-c-1"),  # changing into the ego lane: rear
    ])
    rec = {r.vehicle_id: r for r in Enhancer().enhance(sc)}[0]
    sides = {a.role: a for a in rec.adjacent}
    assert sides["left"].id == "b-c-0" and sides["left"].reachable
    assert sides["right"].id == "b-c-2" and not sides["right"].reachable  # forbidden merge lane
    assert sides["left"].leader.vehicle_id == 1 and sides["left"].follower.vehicle_id == 2
    assert sorted((v.side, v.vehicle_id) for v in rec.surrounding) == [("left", 1), ("right", 3)]
    assert rec.front.vehicle_id == 4 and rec.rear.vehicle_id == 5
    assert [l.id for l in rec.conflict_lanes] == ["j-k-0", "k-b-0", "b-c-2"]
    assert {c.vehicle_id for c in rec.conflicts} == set()  # both mergers are behind the ego
    merger = {r.vehicle_id: r for r in Enhancer().enhance(sc)}[5]
    assert merger.role == "merge" and [c.vehicle_id for c in merger.conflicts] == []
    q = tools.lane_query(sc, 5)
    assert q["changing_to"] == "b-c-1" and q["lane"]["id"] == "b-c-2"


def test_conflict_resolution_two_cavs_agree():
    # merge-lane CAV #0 at 350 and main-lane CAV #1 10 m behind, both 20 m/s: TTCP 0 vs 0.5 s,
    # a near-tie, so priority decides: the merge-lane CAV (p_m + p_e) goes first
    sc = make_scene(1, [(0, CAV, "b-c-1", 350.0, 20.0), (1, CAV, "b-c-0", 340.0, 20.0)])
    r0, r1 = tools.conflict_resolution(sc, 0), tools.conflict_resolution(sc, 1)
    assert r0["order"] == [0, 1] and r1["order"] == [0, 1]
    assert r0["ego_goes_first"] and not r1["ego_goes_first"]
    assert r1["yield_to"] == [0] and r1["constraint"] == "decelerate" and r1["implied_action"] == "SLOWER"
    assert r0["implied_action"] is None and r0["lead_over"] == [1]
    assert r0["pairs"][0]["yielder"] == 1 and r0["pairs"][0]["yielder_action"] == "SLOWER"
    assert r0["pairs"][0]["rule"] == "priority"
    # beyond the tie band the earlier arrival goes first: main CAV 60 m before the ramp CAV's point
    sc2 = scene_one()
    r = tools.conflict_resolution(sc2, 0)
    assert r["order"] == [1, 2, 0] and r["constraint"] == "no_accelerate" and r["implied_action"] == "IDLE"
    r2 = tools.conflict_resolution(sc2, 2)
    assert r2["order"] == [5, 2, 0] and r2["lead_over"] == [0]
    # an HV in a near-tie goes first (it does not negotiate)
    sc3 = make_scene(1, [(0, CAV, "b-c-1", 350.0, 20.0), (1, HV, "b-c-0", 345.0, 20.0)])
    r3 = tools.conflict_resolution(sc3, 0)
    assert r3["yield_to"] == [1] and r3["pairs"][0]["rule"] == "hv" and r3["implied_action"] == "SLOWER"


def test_tool_registry_and_errors():
    sc = scene_one()
    assert set(tools.TOOLS) == {"lane_query", "predict_state", "conflict_check", "conflict_resolution"}
    for name, (fn, schema) in tools.TOOLS.items():
        assert schema["function"]["name"] == name
        assert schema["function"]["parameters"]["required"] == ["vehicle_id"]
        json.dumps(schema)
    assert "error" in tools.run_tool("nope", {"vehicle_id": 0}, sc)
    assert "error" in tools.run_tool("lane_query", {"vehicle_id": 99}, sc)
    assert "error" in tools.run_tool("lane_query", {}, sc)
    assert tools.run_tool("lane_query", '{"vehicle_id": 2}', sc)["vehicle_id"] == 2
    assert tools.run_tool("lane_query", {"id": 2}, sc)["front"]["vehicle_id"] == 1


def test_predict_state_tool():
    pytest.importorskip("ldpd.sim.physics", reason="ldpd.sim.physics (array physics) not available")
    sc = scene_one()
    out = tools.predict_state(sc, 2, action="SLOWER", n_steps=4)
    assert "error" not in out, out
    assert out["n_steps"] == 4 and len(out["t"]) == 5
    roles = {v["vehicle_id"]: v["role"] for v in out["vehicles"]}
    assert roles[2] == "ego" and roles[1] == "front" and roles[3] == "rear"
    ego = next(v for v in out["vehicles"] if v["role"] == "ego")
    assert len(ego["x"]) == 5 and ego["x"][-1] > ego["x"][0] and ego["speed"][-1] < 20.0
    assert out["collision"] is False
    assert "error" in tools.predict_state(sc, 2, action="LANE_RIGHT")  # masked
    json.dumps(out)


# ------------------------------------------------------------------------------------------------
# text protocol
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("text,action", [
    ("Final Answer: SLOWER", SLOWER),
    ("final answer: slow down", SLOWER),
    ("Thought: the gap is fine.\nFinal Answer: **change left**", LANE_LEFT),
    ("**Final Answer:** `LANE_LEFT`.", LANE_LEFT),
    ("Final answer:\ncruise", IDLE),
    ("FINAL ANSWER: Speed Up", FASTER),
    ("Final Answer: 4", SLOWER),
    ("Final Answer: change lane to the right", LANE_RIGHT),
    ("I must not accelerate now.\nFinal Answer: IDLE", IDLE),
    ("I will slow down.", SLOWER),
    ("Let's accelerate", FASTER),
    ("Decelerate to yield; must decelerate.", SLOWER),
    ("Action: decelerate", SLOWER),
    ('{"action": "FASTER"}', FASTER),
    ("Keep speed.", IDLE),
    ("Accelerating is unsafe, so I should slow down.\nI will slow down.", SLOWER),
    ("asdf qwerty", None),
    ("", None),
    ("Should I speed up or slow down? Maybe change left.", None),
    ("Final Answer: fly away", None),
])
def test_parse_final_action(text, action):
    assert tools.parse_action(text) == action


def test_parse_tool_actions():
    p = tools.parse_react('Thought: check first.\nAction: conflict_check {"vehicle_id": 3}\nAction: lane_query {"vehicle_id": 3}')
    assert p.action is None and p.tool_calls == [("conflict_check", {"vehicle_id": 3}), ("lane_query", {"vehicle_id": 3})]
    p = tools.parse_react('Action: Lane_Query\nAction Input: {"vehicle_id": 4}')
    assert p.tool_calls == [("lane_query", {"vehicle_id": 4})]
    p = tools.parse_react("Action: conflict_resolution(vehicle_id=7)")
    assert p.tool_calls == [("conflict_resolution", {"vehicle_id": 7})]
    p = tools.parse_react('Action: conflict_check {"vehicle_id": 1}\nFinal Answer: IDLE')
    assert p.action == IDLE and p.source == "final_answer"


# ------------------------------------------------------------------------------------------------
# planner through litellm against the fake OpenAI-compatible server (real HTTP on 127.0.0.1)
# ------------------------------------------------------------------------------------------------
def env_scene(scenario: int = 1, cavs: int = 6, hvs: int = 2, seed: int = 0, steps: int = 0) -> Scene:
    from ldpd.envs.merge import MergeEnv

    env = MergeEnv(config={"scenario": scenario, "density": "hard", "cav_range": [cavs, cavs], "hv_range": [hvs, hvs]})
    env.reset(seed=seed)
    for _ in range(steps):
        env.step(np.full(env.n_slots, IDLE, dtype=np.int64))
    return env.scene()


def _ego(body: dict) -> dict:
    for m in body["messages"]:
        if m.get("role") == "user":
            blk = record_from_text(m.get("content") or "")
            if blk:
                return blk
    raise AssertionError("no ego block in the request")


def _first_turn(body: dict) -> bool:
    return len(body["messages"]) == 2


def scripted(cases: dict[int, object]):
    """A FakeLLMServer responder: behaviour by the ego's agent slot and the turn."""

    def responder(body):
        ego = _ego(body)
        case = cases.get(ego["slot"], "final_idle")
        if case == "tools_then_final":
            if _first_turn(body):
                return {"tool_calls": [{"name": "conflict_check", "arguments": {"vehicle_id": ego["vehicle_id"]}},
                                       {"name": "lane_query", "arguments": {"vehicle_id": ego["vehicle_id"]}}]}
            assert body["messages"][-1]["role"] == "tool"
            payload = json.loads(body["messages"][-1]["content"])
            assert payload["tool"] == "lane_query" and payload["vehicle_id"] == ego["vehicle_id"]
            return {"text": "Thought: the lane is clear.\nFinal Answer: cruise"}
        if case == "text_protocol":
            if _first_turn(body):
                return {"text": f'Thought: check.\nAction: conflict_check {{"vehicle_id": {ego["vehicle_id"]}}}'}
            assert body["messages"][-1]["content"].startswith("Observation:")
            return {"text": "Thought: ok.\nFinal Answer: speed up"}
        if case == "forever_tools":
            return {"tool_calls": [{"name": "lane_query", "arguments": {"vehicle_id": ego["vehicle_id"]}}]}
        if case == "final_idle":
            return {"text": "Final Answer: IDLE"}
        return case

    return responder


CASES_A = {
    0: "tools_then_final",
    1: {"text": "I will slow down."},
    2: {"garbage": True},
    3: {"text": "Thought: overtake.\nFinal Answer: change right"},  # LANE_RIGHT is masked here
    4: {"status": 500},
    5: {"stall": 3.0, "text": "Final Answer: IDLE"},
}
CASES_B = {0: "forever_tools", 1: {"text": "asdf qwerty"}, 2: "text_protocol", 3: {"text": '{"action": "SLOWER"}'}}


@pytest.fixture(scope="module", autouse=True)
def _warm_litellm():
    """Pay litellm's lazy imports (done inside the first request) before the timed tests, so the
    1 s timeouts below only ever fire on the scripted stall, even on a loaded machine."""
    from fake_llm import FakeLLMServer

    from ldpd.teacher.llm import LLMClient, LLMRequest

    with FakeLLMServer() as srv:
        r = LLMClient("openai/fake", api_base=srv.api_base, timeout_s=60, num_retries=0).complete(
            LLMRequest(messages=[{"role": "user", "content": "hi"}]))
        assert r.ok, r.error
    yield


def fake_client(fake_llm, **kw):
    from ldpd.teacher.llm import LLMClient

    kw.setdefault("timeout_s", 1.0)
    kw.setdefault("num_retries", 0)
    return LLMClient("openai/fake", api_base=fake_llm.api_base, supports_tools=True, **kw)


def test_planner_categories_over_http(fake_llm):
    from ldpd.teacher.planner import Planner

    sc = env_scene()
    assert not sc.action_mask[:, LANE_RIGHT].any()
    fake_llm.responder = scripted(CASES_A)
    planner = Planner(fake_client(fake_llm), max_turns=3, use_tools=True)
    res = planner.plan(sc)
    assert [r.slot for r in res] == list(range(6))
    by = {r.slot: r for r in res}
    assert by[0].error is None and by[0].action == IDLE and by[0].turns == 2, by[0]
    assert [t["name"] for t in by[0].tool_calls] == ["conflict_check", "lane_query"]
    assert all(t["ok"] for t in by[0].tool_calls) and "lane is clear" in by[0].reason
    # "I will slow down." names no Final Answer: refused by default, taken only with loose_parse
    assert by[1].action is None and by[1].error == "unparseable"
    assert by[2].action is None and by[2].error == "bad_response"
    assert by[3].action is None and by[3].error == "unavailable_action" and by[3].proposed == LANE_RIGHT
    assert by[4].error == "http_500"
    assert by[5].error == "timeout"
    # tools were offered natively, with the system prompt and the scenario text
    first = fake_llm.requests[0]
    assert {t["function"]["name"] for t in first["tools"]} == set(tools.TOOLS)
    assert first["messages"][0]["role"] == "system" and "Final Answer" in first["messages"][0]["content"]

    fake_llm.responder = scripted(CASES_B)
    res = {r.slot: r for r in Planner(fake_client(fake_llm), max_turns=2, use_tools=False).plan(sc)}
    assert res[0].error == "max_turns" and res[0].turns == 2 and len(res[0].tool_calls) == 2
    assert res[1].error == "unparseable"
    assert res[2].action == FASTER and res[2].turns == 2 and res[2].tool_calls[0]["name"] == "conflict_check"
    assert res[3].action == SLOWER
    assert res[4].action == IDLE and res[4].turns == 1
    no_tools = [b for b in fake_llm.requests[-8:]]
    assert all(not b.get("tools") for b in no_tools)
    assert "Action: <tool>" in no_tools[0]["messages"][0]["content"]

    fake_llm.responder = scripted(CASES_A)
    loose = {r.slot: r for r in Planner(fake_client(fake_llm), max_turns=3, use_tools=True,
                                        loose_parse=True).plan(sc)}
    assert loose[1].action == SLOWER and loose[1].parse_source == "mention"


def test_teacher_counts_fallbacks_by_category(fake_llm, caplog):
    pytest.importorskip("ldpd.teacher.safety_checker", reason="the Safety Checker is not available")
    from ldpd.teacher.teacher import Teacher

    sc = env_scene()
    fake_llm.responder = scripted(CASES_A)
    os.environ["LDPD_TEST_SECRET_KEY"] = "sk-very-secret-0123456789"
    try:
        teacher = Teacher({"model": "openai/fake", "api_base": fake_llm.api_base, "api_key_env": "LDPD_TEST_SECRET_KEY",
                           "timeout_s": 1.0, "num_retries": 0, "use_tools": True, "supports_tools": True,
                           "max_turns": 3})
        with caplog.at_level(logging.INFO, logger="ldpd.teacher"):
            d1 = teacher.decide(sc)
            d2 = teacher.decide(sc)
        assert fake_llm.request_headers[0]["authorization"] == "Bearer sk-very-secret-0123456789"
    finally:
        del os.environ["LDPD_TEST_SECRET_KEY"]
    for d in (d1, d2):
        assert d.fallback.tolist() == [False, True, True, True, True, True]
        assert d.valid.all() and (d.action >= 0).all()
        assert all(sc.action_mask[i, d.action[i]] for i in range(6))
    st = teacher.stats_dict()
    assert st["teacher/fallbacks"] == 10 and st["teacher/cav_decisions"] == 12
    for cat in ("unparseable", "bad_response", "unavailable_action", "http_500", "timeout"):
        assert st[f"teacher/fallback/{cat}"] == 2, cat
    assert st["teacher/requests"] == fake_llm.count == 14  # slot 0: 2 turns, others 1, twice
    assert st["teacher/tokens"] > 0 and "teacher/cost" in st and "teacher/latency_s" in st
    assert "teacher/cache_hits" in st and "teacher/corrections" in st
    logged = [r.getMessage() for r in caplog.records if r.name == "ldpd.teacher.teacher"]
    assert len(logged) == 5  # once per category, not per step
    blob = json.dumps(st) + " ".join(d1.reasoning + d2.reasoning) + " ".join(r.getMessage() for r in caplog.records)
    assert "sk-very-secret" not in blob and "sk-very-secret" not in repr(teacher)


def test_second_run_is_served_from_the_cache(fake_llm, tmp_path):
    from ldpd.teacher.planner import Planner

    sc = env_scene(cavs=3)
    fake_llm.responder = scripted({0: "tools_then_final", 1: "tools_then_final", 2: {"text": "Final Answer: slow down"}})
    r1 = Planner(fake_client(fake_llm, cache_dir=tmp_path), use_tools=True).plan(sc)
    n = fake_llm.count
    assert n == 5
    client2 = fake_client(fake_llm, cache_dir=tmp_path)
    r2 = Planner(client2, use_tools=True).plan(sc)
    assert fake_llm.count == n  # zero new server requests
    assert client2.stats.requests == 0 and client2.stats.cache_hits == 5
    assert [(r.action, r.turns, r.reason) for r in r1] == [(r.action, r.turns, r.reason) for r in r2]


# ------------------------------------------------------------------------------------------------
# the expert provider and the Teacher on MergeEnv
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("use_tools", [True, False])
def test_expert_provider_matches_rule(use_tools):
    from ldpd.teacher.expert import expert_action
    from ldpd.teacher.teacher import Teacher

    teacher = Teacher({"model": "ldpd_expert/v1", "use_tools": use_tools}, safety={"teacher": False})
    checked = 0
    for scenario, seed, steps in ((1, 1, 0), (1, 2, 12), (2, 3, 20), (2, 4, 30)):
        sc = env_scene(scenario, cavs=4, hvs=4, seed=seed, steps=steps)
        d = teacher.decide(sc)
        assert not d.fallback.any() and not d.corrected.any()
        for p in d.plans:
            a, thought = expert_action(sc, p.vehicle_id)
            assert d.action[p.slot] == a, (scenario, seed, p)
            assert p.turns == 2 and len(p.tool_calls) == 3 and "Final Answer" in p.reason
            checked += 1
    assert checked >= 12
    st = teacher.stats_dict()
    assert st["teacher/requests"] == 2 * checked and st["teacher/errors"] == 0


def test_teacher_decide_probs_on_merge_env():
    pytest.importorskip("ldpd.teacher.safety_checker", reason="the Safety Checker is not available")
    from ldpd.envs.merge import MergeEnv
    from ldpd.teacher.teacher import Teacher

    env = MergeEnv(config={"scenario": 2, "density": "medium"})
    env.reset(seed=5)
    teacher = Teacher({"model": "ldpd_expert/v1", "epsilon": 0.01})
    for _ in range(6):
        sc = env.scene()
        d = teacher.decide(sc)
        alive = sc.agent_vehicle >= 0
        A = sc.agent_vehicle.shape[0]
        assert d.action.shape == (A,) and d.action.dtype == np.int64
        assert d.probs.shape == (A, 5) and d.probs.dtype == np.float32
        assert np.allclose(d.probs.sum(1), 1.0, atol=1e-6)
        assert (d.valid == alive).all() and (d.action[~alive] == -1).all()
        assert len(d.reasoning) == A
        for i in np.flatnonzero(alive):
            m = sc.action_mask[i]
            assert (d.probs[i, ~m] == 0).all()
            k = int(m.sum())
            assert d.probs[i, d.action[i]] == pytest.approx(1 - 0.01 * (k - 1))
            others = m.copy()
            others[d.action[i]] = False
            assert np.allclose(d.probs[i, others], 0.01)
            assert "Final Answer" in d.reasoning[i]
        for i in np.flatnonzero(~alive):
            assert np.allclose(d.probs[i], 0.2)
        env.step(np.where(d.valid, d.action, IDLE))
    st = teacher.stats_dict()
    assert st["teacher/decisions"] == 6 and st["teacher/fallbacks"] == 0 and st["teacher/safety/calls"] == 6


def test_teacher_probs_definition():
    from ldpd.teacher.teacher import teacher_probs

    mask = np.array([[False, True, False, True, True], [True] * 5, [False, True, False, False, False]])
    p = teacher_probs(np.array([3, -1, 1]), mask, np.array([True, False, True]), 0.01)
    assert np.allclose(p[0], [0, 0.01, 0, 0.98, 0.01])
    assert np.allclose(p[1], 0.2)
    assert np.allclose(p[2], [0, 1, 0, 0, 0])


def test_teacher_config_validation():
    from ldpd.teacher.teacher import Teacher

    with pytest.raises(ValueError, match="unknown teacher config"):
        Teacher({"modle": "x"})
    with pytest.raises(ValueError, match="epsilon"):
        Teacher({"epsilon": 1.5}, safety={"teacher": False})
    # config files / OmegaConf str fields hand booleans over as strings
    assert Teacher({"use_tools": "True"}, safety={"teacher": False}).planner.use_tools is True
    assert Teacher({"use_tools": "false"}, safety={"teacher": False}).planner.use_tools is False
    with pytest.raises(ValueError, match="use_tools"):
        Teacher({"use_tools": "sometimes"}, safety={"teacher": False})


def test_query_modes_ask_only_some_cavs(fake_llm):
    """teacher.query: `every` asks the LLM for every alive CAV; `conflict` only for CAVs on the
    ramp / merge lane or with a non-safe conflict; `every_k` only on steps 0, k, 2k, ... The CAVs
    that do not ask take the offline expert's action (counted as expert_answers)."""
    from ldpd.teacher.expert import expert_action
    from ldpd.teacher.teacher import Teacher

    fake_llm.responder = lambda body: {"text": "Thought: keep lane.\nFinal Answer: IDLE"}
    sc = env_scene(cavs=6, hvs=2, steps=3)  # decision step 3
    n = int((sc.agent_vehicle >= 0).sum())

    def run(**kw):
        before = fake_llm.count
        t = Teacher({"model": "openai/fake", "api_base": fake_llm.api_base, "timeout_s": 5.0,
                     "num_retries": 0, "use_tools": False, **kw}, safety={"teacher": False})
        d = t.decide(sc)
        st = t.stats_dict()
        return d, fake_llm.count - before, st["teacher/expert_answers"], t

    d, req, expert, _ = run()
    assert (req, expert) == (n, 0) and (d.action[d.valid] == IDLE).all()
    d, req, expert, t = run(query="conflict")
    recs = t.enhancer.enhance(sc)
    asking = [r for r in recs if r.role in ("ramp", "merge") or any(c.level != "safe" for c in r.conflicts)]
    assert 0 < len(asking) < n and (req, expert) == (len(asking), n - len(asking))
    for r in recs:  # the others: exactly the expert's action
        if r not in asking:
            assert d.action[r.slot] == expert_action(sc, r.vehicle_id)[0]
        else:
            assert d.action[r.slot] == IDLE
    d, req, expert, _ = run(query="every_k", query_k=2)  # step 3: nobody asks
    assert (req, expert) == (0, n) and not d.fallback.any()
    d, req, expert, _ = run(query="every_k", query_k=3)  # step 3: everybody asks
    assert (req, expert) == (n, 0)
    with pytest.raises(ValueError, match="query"):
        Teacher({"model": "openai/fake", "query": "sometimes"})


def test_query_modes_leave_the_react_experts_labels_unchanged():
    """With the expert through the ReAct loop, `conflict` and `every_k` cut the requests and
    keep every label: a CAV that does not ask takes expert_action, which is what the expert
    would have answered."""
    from ldpd.teacher.teacher import Teacher

    scenes = [env_scene(scenario=sc, cavs=6, hvs=3, seed=seed, steps=steps)
              for sc in (1, 2) for seed, steps in ((0, 3), (1, 5), (2, 10))]

    def run(**kw):
        t = Teacher({"model": "ldpd_expert/v1", **kw}, seed=0)
        ds = [t.decide(sc) for sc in scenes]
        return ds, t.stats_dict()

    every, st_every = run()
    for kw in ({"query": "conflict"}, {"query": "every_k", "query_k": 5}):
        ds, st = run(**kw)
        for a, b in zip(every, ds):
            assert (a.action == b.action).all() and (a.probs == b.probs).all() and (a.valid == b.valid).all()
        assert st["teacher/requests"] < st_every["teacher/requests"], kw
        assert st["teacher/expert_answers"] > 0 and st_every["teacher/expert_answers"] == 0
        cavs = st_every["teacher/cav_decisions"]
        assert st["teacher/cav_decisions"] == cavs
