import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def fake_llm():
    """A running FakeLLMServer (tests/fake_llm.py) on 127.0.0.1; stopped after the test."""
    from fake_llm import FakeLLMServer

    with FakeLLMServer() as server:
        yield server
