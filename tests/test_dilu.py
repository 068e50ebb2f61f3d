"""The DiLu-style driver: memory, retrieval by similarity, reflection after a collision."""

import json
import os
import subprocess
import sys

import pytest

from ldpd.dilu import Memory, tokens


def test_tokens_round_numbers_so_close_states_match():
    assert tokens("speed 20.4 m/s, gap -3.6 m") == ["speed", "20", "m", "s", "gap", "-4", "m"]


def test_memory_retrieves_the_most_similar_experience_and_persists(tmp_path):
    m = Memory(tmp_path / "mem.jsonl")
    m.add("ego on the ramp, conflict with HV #3 at the merge point, TTCP gap 1.2 s", 4,
          "slow down", "reflection")
    m.add("ego on the left main lane, no conflict, front gap 80 m", 3, "free road", "success")
    m.add("ego on the right main lane, HV merging ahead, gap 12 m", 1, "keep", "success")
    best = m.retrieve("ego on the ramp with a conflict at the merge point, TTCP gap 1.4 s", 2)
    assert best[0]["action"] == "SLOWER" and best[0]["kind"] == "reflection"
    assert best[0]["similarity"] > best[1]["similarity"] > 0
    assert len((tmp_path / "mem.jsonl").read_text().splitlines()) == 3  # on disk at once
    again = Memory(tmp_path / "run2" / "mem.jsonl", initial=tmp_path / "mem.jsonl")
    assert [i["action"] for i in again.items] == ["SLOWER", "FASTER", "IDLE"]
    (tmp_path / "bad.jsonl").write_text('{"description": "x", "action": "IDLE"}\nnot json\n')
    with pytest.raises(ValueError, match="bad.jsonl:2"):
        Memory(tmp_path / "m3.jsonl", initial=tmp_path / "bad.jsonl")


def test_dilu_driver_reflects_on_collisions_and_uses_its_memory(fake_llm, tmp_path):
    """A model that always speeds up crashes; asked to reflect it says SLOWER, which goes to
    memory; the prompts of the later episodes carry the retrieved experiences."""
    bodies = []

    def responder(body):
        bodies.append(body)
        last = body["messages"][-1]["content"]
        if "Reflection:" in last:
            return {"text": "Thought: I was too fast for the merging traffic.\nFinal Answer: SLOWER"}
        return {"text": "Thought: go.\nFinal Answer: FASTER"}

    fake_llm.responder = responder
    run = tmp_path / "dilu"
    env = {**os.environ, "LITELLM_LOCAL_MODEL_COST_MAP": "True", "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "ldpd.evaluate", "driver=dilu", "scenario=2",
                        "density=hard", "eval.seeds=[0,20,40]", "teacher.model=openai/fake",
                        f"teacher.api_base={fake_llm.api_base}", "teacher.use_tools=false",
                        "teacher.cache_mode=off", "record.enabled=false",
                        f"hydra.run.dir={run}"], capture_output=True, text=True, env=env,
                       timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((run / "eval.json").read_text())
    assert res["algo"] == "driver_dilu" and res["model"] == "openai/fake"
    assert res["collision_rate"] > 0 and res["dilu"]["reflections"] >= 1
    mem = [json.loads(line) for line in (run / "dilu_memory.jsonl").read_text().splitlines()]
    assert len(mem) == res["dilu"]["memory"] >= 1
    refl = [m for m in mem if m["kind"] == "reflection"]
    assert refl and all(m["action"] == "SLOWER" for m in refl)
    assert res["dilu"]["corrections"] == len(refl)
    # after the first reflection the system prompt lists past experiences
    sys_prompts = [b["messages"][0]["content"] for b in bodies]
    assert not any("Past driving experiences" in p for p in sys_prompts[:3])
    assert any("Past driving experiences" in p and "SLOWER" in p for p in sys_prompts)
