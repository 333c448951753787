"""The code-generation generator: ideas, the chat client, and the idea -> brief -> code ->
test-and-repair loop end to end over HTTP.

The model's part is played by `recorded_chat.RecordedChatServer`, a real local HTTP server
replaying answers written in advance (tests/trainer/craft/data/codegen/): these tests check
the loop's behaviour and counts, not any model's yield. Generated code runs only in the
validation sandbox's subprocesses.
"""

from __future__ import annotations

import json
import logging
import socket

import pytest

from tests.trainer.craft.recorded_chat import RecordedChatServer, request_step
from trainer.lab.craft import codegen, ideas
from trainer.lab.craft.chat import ChatClient, ChatError, chat_url
from trainer.lab.craft.codegen import (
    extract_code,
    generate_from_endpoint,
    parse_verdict,
    strip_thinking,
)
from trainer.lab.craft.ideas import STRATEGIES, idea_hash, sample_ideas

KEY_ENV = "PINFACTORY_CRAFT_TEST_KEY"
SECRET = "sk-test-8f2d61c0e4b94f0aa1d7"


# ---------------------------------------------------------------------- ideas


def test_ideas_are_reproducible_distinct_and_cover_the_four_strategies():
    a, b = sample_ideas(400, seed=11), sample_ideas(400, seed=11)
    assert [i.text for i in a] == [i.text for i in b]
    assert [i.text for i in sample_ideas(400, seed=12)] != [i.text for i in a]
    assert len({i.hash for i in a}) == 400
    assert {i.strategy for i in a} == set(STRATEGIES)
    genre = next(i for i in a if i.strategy == "genre-blend")
    assert len(genre.parts["genres"]) == 3 and "Win:" in genre.text and "Lose:" in genre.text
    assert len(next(i for i in a if i.strategy == "mechanical").parts["mechanics"]) == 4
    # exact duplicates up to case, spacing and punctuation hash alike; variations do not
    assert idea_hash("A blend of  Snake, pinball!") == idea_hash("a blend of snake pinball")
    assert idea_hash("a blend of snake pinball") != idea_hash("a blend of snake and pinball")
    with pytest.raises(ValueError, match="count -1"):
        sample_ideas(-1, seed=0)
    with pytest.raises(ValueError, match="strategies"):
        sample_ideas(3, seed=0, strategies=("platform-shuffle",))



def test_duplicate_ideas_are_drawn_again_and_a_small_pool_is_one_error(monkeypatch):
    # two concepts and no numbers: two distinct ideas at most, whatever the draws
    monkeypatch.setattr(ideas, "EXPERIMENTAL", ("a game of one pixel", "a game of one line"))
    monkeypatch.setattr(ideas, "_concrete", lambda rng: ({}, "Win: stay. Lose: move."))
    two = sample_ideas(2, seed=5, strategies=("experimental",))
    assert sorted(i.text for i in two) == ["A game of one line. Win: stay. Lose: move.",
                                           "A game of one pixel. Win: stay. Lose: move."]
    with pytest.raises(ValueError, match=r"count 3: the pools gave only 2 distinct ideas"):
        sample_ideas(3, seed=5, strategies=("experimental",))


# ---------------------------------------------------------------------- parsing


def test_code_blocks_and_verdicts_are_read_from_answers():
    code = "import numpy as np\n\n\ndef make_env():\n    return None\n"
    assert extract_code(f"<think>```python\ndef make_env(): pass\n```</think>Here:\n"
                        f"```python\n{code}```\ntext") == code
    assert extract_code(f"```bash\npip install x\n```\n```\n{code}```") == code
    assert extract_code(code) == code  # a bare file
    assert extract_code("```python\nprint('no factory')\n```") is None
    assert extract_code("no code at all") is None
    assert parse_verdict("fine.\n**VERDICT: VIABLE**") == (True, "viable")
    assert parse_verdict("VERDICT: VIABLE\n...\nVERDICT: NOT VIABLE - reward unbounded") == \
        (False, "reward unbounded")
    assert parse_verdict("**VERDICT: NOT VIABLE - no loss condition**") == \
        (False, "no loss condition")
    assert parse_verdict("looks good") == (False, "the critique ends in no VERDICT line")
    assert strip_thinking("<think>VERDICT: VIABLE</think>x") == "x"


def test_chat_url_accepts_a_root_a_v1_base_or_the_full_url():
    full = "http://127.0.0.1:8080/v1/chat/completions"
    for endpoint in ("http://127.0.0.1:8080", "http://127.0.0.1:8080/", "http://127.0.0.1:8080/v1",
                     "http://127.0.0.1:8080/v1/", full):
        assert chat_url(endpoint) == full
    assert chat_url("https://h.example/api/v1") == "https://h.example/api/v1/chat/completions"
    for bad in ("127.0.0.1:8080", "ftp://h/v1", "http://h/v1?x=1", ""):
        with pytest.raises(ValueError, match="endpoint"):
            chat_url(bad)
    with pytest.raises(ValueError, match="no credentials"):
        chat_url("http://user:pw@h/v1")


# ---------------------------------------------------------------------- the loop end to end


def test_loop_end_to_end_counts_repairs_and_keeps_the_key_out_of_files_and_logs(
        tmp_path, monkeypatch, caplog, capfd):
    monkeypatch.setenv(KEY_ENV, SECRET)
    out = tmp_path / "out"
    lines: list[str] = []
    caplog.set_level(logging.DEBUG)
    with RecordedChatServer() as server:
        doc = generate_from_endpoint(server.url + "/v1", "recorded-responses", 6, out, seed=3,
                                     api_key_env=KEY_ENV, progress=lines.append)
    assert server.remaining() == []  # every recorded answer was asked for, in order
    stages = {row["stage"]: (row["input"], row["output"]) for row in doc["stages"]}
    assert stages == {"ideas": (None, 6), "briefs": (6, 5), "code": (5, 3), "tests": (3, 2)}
    assert doc["tests"] == {"initial": 1, "failing_initially": 2, "fixed_by_repair_1": 1,
                            "fixed_by_repair_2": 0, "fixed_by_repair_3": 0, "unfixed": 1}
    assert doc["rejections"] == {"viability": 1, "no_code": 1, "load": 1,
                                 "unfixed": {"api": 1}}
    assert doc["overall"]["output"] == 2 and doc["accepted_ids"] == ["code-00000", "code-00001"]
    assert json.loads((out / "codegen.json").read_text()) == doc
    assert len(lines) == 6 and lines[0] == "code-00000: accepted after 0 repair(s)"

    rows = {r["id"]: r for r in doc["candidates"]}
    good, fixed, never = rows["code-00000"], rows["code-00001"], rows["code-00002"]
    assert (good["outcome"], good["repairs_used"]) == ("accepted", 0)
    assert fixed["outcome"] == "accepted" and fixed["repairs_used"] == 1
    assert fixed["attempts"][0]["stage"] == "determinism"
    assert never["outcome"] == "unfixed" and never["repairs_used"] == 3
    assert [a["stage"] for a in never["attempts"]] == ["api", "api", "load", "api"]
    assert rows["code-00003"]["outcome"] == "viability"
    assert "action space" in rows["code-00003"]["reason"]
    assert (rows["code-00004"]["outcome"], rows["code-00004"]["stage"]) == ("load", "load")
    assert rows["code-00005"]["outcome"] == "no_code"

    # each repair request carries the failing stage's message; three at most
    steps = [request_step(r.body) for r in server.requests]
    assert steps.count("repair-1") == 2 and steps.count("repair-3") == 1
    assert "repair-4" not in steps
    repairs = [r for r in server.requests if request_step(r.body).startswith("repair-")]
    assert fixed["attempts"][0]["reason"] in repairs[0].prompt
    assert "stage 'determinism' failed" in repairs[0].prompt
    for attempt, request in zip(never["attempts"][:3], repairs[1:], strict=True):
        assert attempt["reason"] in request.prompt
    assert "84x84x3 uint8 RGB" in server.requests[0].prompt
    assert "MultiDiscrete([5, 2, 2])" in server.requests[0].prompt
    body = server.requests[0].body
    assert body["model"] == "recorded-responses" and body["stream"] is False
    assert isinstance(body["seed"], int) and body["max_tokens"] > 0

    # the folders: accepted ones ready for `craft validate`, the rest under rejected/
    cand = json.loads((out / "code-00000" / "candidate.json").read_text())
    assert cand["source"] == "code" and cand["id"] == "code-00000"
    assert cand["format"] == "pinfactory-craft-candidate"
    for name in ("env.py", "idea.txt", "brief.md", "chat.jsonl", "attempts.jsonl"):
        assert (out / "code-00000" / name).is_file()
    assert "self.np_random.integers" in (out / "code-00001" / "env.py").read_text()
    assert sorted(p.name for p in (out / "rejected").iterdir()) == \
        ["code-00002", "code-00003", "code-00004", "code-00005"]

    # the key: sent as a bearer header on every request, written nowhere, logged nowhere
    assert all(r.headers.get("Authorization") == f"Bearer {SECRET}" for r in server.requests)
    for path in out.rglob("*"):
        if path.is_file():
            assert SECRET.encode() not in path.read_bytes(), path
    assert SECRET not in caplog.text and SECRET not in "\n".join(lines)
    assert SECRET not in "".join(capfd.readouterr())
    assert SECRET not in repr(ChatClient(server.url, "m", api_key_env=KEY_ENV))


def test_generated_code_cannot_see_the_api_key(tmp_path, monkeypatch):
    monkeypatch.setenv(KEY_ENV, SECRET)
    with RecordedChatServer(("key_probe",)) as server:
        doc = generate_from_endpoint(server.url, "m", 1, tmp_path / "out", seed=0,
                                     api_key_env=KEY_ENV)
    assert server.requests[0].headers["Authorization"] == f"Bearer {SECRET}"
    assert doc["candidates"][0]["reason"] == ""
    assert doc["accepted_ids"] == ["code-00000"]


# ---------------------------------------------------------------------- endpoint errors


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ask(client: ChatClient) -> None:
    client.complete([{"role": "user", "content": "Write a design brief"}])


def test_endpoint_errors_are_one_clear_line_naming_the_url(tmp_path, monkeypatch):
    with RecordedChatServer(mode="status", status=500) as server:
        with pytest.raises(ChatError) as err:
            _ask(ChatClient(server.url, "m"))
    assert str(err.value) == (f"{server.url}/v1/chat/completions: HTTP 500 Internal Server "
                              'Error: {"error": "model is loading"}')

    port = _free_port()
    with pytest.raises(ChatError, match=rf"^http://127\.0\.0\.1:{port}/v1/chat/completions: "
                                        r"cannot connect \(.*refused"):
        _ask(ChatClient(f"http://127.0.0.1:{port}", "m"))

    with RecordedChatServer(mode="not_json") as server:
        with pytest.raises(ChatError, match=r"/v1/chat/completions: answer is not JSON "
                                            r"\(starts '<html>"):
            _ask(ChatClient(server.url, "m"))
    with RecordedChatServer(mode="huge", huge_bytes=64 << 10) as server:
        with pytest.raises(ChatError, match="larger than max_response_bytes 4096"):
            _ask(ChatClient(server.url, "m", max_response_bytes=4096))
    with RecordedChatServer(mode="slow", delay_s=1.0) as server:
        with pytest.raises(ChatError, match=r"no answer within 0\.2 s"):
            _ask(ChatClient(server.url, "m", timeout_s=0.2))
    # a redirect is refused, so the key never follows it
    monkeypatch.setenv(KEY_ENV, SECRET)
    with RecordedChatServer(mode="redirect") as server:
        with pytest.raises(ChatError, match=r"HTTP 307 .*\(to http://127\.0\.0\.1:9/elsewhere\)"):
            _ask(ChatClient(server.url, "m", api_key_env=KEY_ENV))
    assert len(server.requests) == 1
    # a key variable that is named but unset is an error naming it, never a request without it
    with RecordedChatServer() as server:
        client = ChatClient(server.url, "m", api_key_env=KEY_ENV)
        monkeypatch.delenv(KEY_ENV)
        with pytest.raises(ChatError, match=f"{KEY_ENV} is unset or empty"):
            _ask(client)
        with pytest.raises(ChatError, match=f"{KEY_ENV} is unset or empty"):
            generate_from_endpoint(server.url, "m", 1, tmp_path / "out", seed=0,
                                   api_key_env=KEY_ENV)
    assert server.requests == [] and not (tmp_path / "out").exists()
    # a server on this machine is reached directly, whatever http_proxy says
    monkeypatch.setenv("http_proxy", f"http://127.0.0.1:{port}")
    monkeypatch.setenv("HTTP_PROXY", f"http://127.0.0.1:{port}")
    with RecordedChatServer(("good",)) as server:
        reply = ChatClient(server.url, "m").complete(
            [{"role": "user", "content": "Write a design brief for ..."}])
    assert reply.content.startswith("# Fruit Catch") and reply.finish_reason == "stop"


def test_an_endpoint_error_stops_the_run_and_is_recorded(tmp_path):
    out = tmp_path / "out"
    with RecordedChatServer(mode="status", status=503) as server:
        with pytest.raises(ChatError, match="HTTP 503"):
            generate_from_endpoint(server.url, "m", 4, out, seed=0)
    doc = json.loads((out / "codegen.json").read_text())
    assert "HTTP 503" in doc["error"] and doc["done"] == 0 and doc["count"] == 4
    with pytest.raises(ValueError, match=r"repairs 11: must be an integer in \[0, 10\]"):
        generate_from_endpoint(server.url, "m", 1, tmp_path / "o2", seed=0, repairs=11)
    with pytest.raises(ValueError, match="count 0"):
        generate_from_endpoint(server.url, "m", 0, tmp_path / "o3", seed=0)
    assert codegen.MAX_REPAIRS == 10
