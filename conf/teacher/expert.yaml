# The offline default teacher: the same ReAct loop through litellm, with a deterministic planner
# model registered in-process (no LLM needed).
kind: expert
model: ldpd_expert/v1
