"""`pinfactory craft` end to end on a few candidates: generate -> validate -> validation.json
-> rollouts, and its mistakes in one line."""

from __future__ import annotations

import json

from device.command_line import main
from trainer.lab.craft.privileged_rollouts import load_rollouts
from trainer.lab.craft.validation import accepted_ids


def test_generate_validate_rollouts(tmp_path, capsys):
    out = tmp_path / "cands"
    assert main(["craft", "generate", "--family", "tetris", "--count", "1", "--out", str(out),
                 "--seed", "1"]) == 0
    assert "wrote 1 tetris candidates" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["tetris-00000"]
    assert main(["craft", "validate", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "stage            input  output  pass rate" in text
    assert "overall              1       1     100.0%" in text
    doc = json.loads((out / "validation.json").read_text())
    assert doc["format"] == "pinfactory-craft-validation" and doc["version"] == 1
    assert [r["stage"] for r in doc["stages"]] == ["load", "api", "invariants", "determinism",
                                                   "random_agent", "privileged"]
    assert [v["id"] for v in doc["verdicts"]] == ["tetris-00000"]
    assert set(doc["verdicts"][0]) == {"id", "accepted", "stage", "reason", "stats"}
    assert accepted_ids(out) == ["tetris-00000"]
    assert main(["craft", "rollouts", str(out), "--transitions", "30"]) == 0
    assert "recorded 30 privileged transitions of 1 candidates" in capsys.readouterr().out
    t = load_rollouts(out / "rollouts" / "tetris-00000")
    assert len(t) == 30 and t.obs.shape == (30, 84, 84, 3)
    assert main(["craft", "rollouts", str(out), "--transitions", "30"]) == 2
    assert "exists; pass --force" in capsys.readouterr().err


def test_mistakes_are_one_line(tmp_path, capsys):
    assert main(["craft", "validate", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pinfactory craft validate: error: ") and "holds no candidate" in err
    assert main(["craft", "generate", "--family", "pong", "--count", "2", "--out",
                 str(tmp_path / "x")]) == 2
    assert "family = 'pong': unknown" in capsys.readouterr().err
    assert main(["craft", "generate", "--generator", "codegen", "--count", "2", "--out",
                 str(tmp_path / "x")]) == 2
    assert "needs --endpoint URL and --model NAME" in capsys.readouterr().err
    assert main(["craft", "rollouts", str(tmp_path), "--transitions", "5"]) == 2
    assert "run `pinfactory craft validate" in capsys.readouterr().err


def test_generate_with_codegen_delegates_to_the_code_generator(tmp_path, capsys):
    from tests.trainer.craft.recorded_chat import RecordedChatServer

    out = tmp_path / "code"
    with RecordedChatServer(("good",)) as server:  # recorded answers, not a model
        assert main(["craft", "generate", "--generator", "codegen", "--endpoint", server.url,
                     "--model", "recorded", "--count", "1", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "stage" in text and f"wrote code candidates to {out}" in text
    folders = [p for p in out.iterdir() if (p / "candidate.json").is_file()]
    assert len(folders) == 1 and (folders[0] / "env.py").is_file()
