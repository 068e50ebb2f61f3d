# A real LLM through litellm: teacher=llm teacher.model=openai/<name> teacher.api_base=http://...
# Keys come from the provider's usual environment variable (or teacher.api_key_env).
kind: llm
model: openai/gpt-4o-mini
timeout_s: 30
cache_dir: ${oc.env:HOME}/.cache/ldpd/llm
