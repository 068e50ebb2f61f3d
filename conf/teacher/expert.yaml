# The offline default teacher: the same ReAct loop through litellm, with a deterministic planner
# model registered in-process (teacher.model's default, ldpd_expert/v1; no LLM needed).
kind: expert
