"""`pinfactory serve` options: each handler's own options, and combinations that cannot work,
are one error line naming the option."""

from __future__ import annotations

import pytest

from device.command_line import main


@pytest.mark.parametrize(("argv", "message"), [
    (["run", "--units", "a"], "--units: applies to --handler graph, not heads"),
    (["run", "--handler", "graph", "--mode", "server-only"],
     "--mode: applies to --handler heads, not graph"),
    (["run", "--raw-age"], "--raw-age: applies to --handler calf, not heads"),
    (["g.toml", "--handler", "graph"], "--handler graph needs --units"),
    (["run", "--unix", "/tmp/s", "--transport", "udp"], "--unix: a Unix socket is a stream"),
    (["run", "--transport", "udp", "--tls-cert", "c", "--tls-key", "k"],
     "--tls-cert: TLS needs --transport tcp or --unix"),
    (["run", "--tls-cert", "c"], "--tls-cert and --tls-key go together"),
])
def test_option_mistakes_are_one_line(argv, message, capsys):
    assert main(["serve", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pinfactory serve: error:") and message in err[0]


@pytest.mark.parametrize("flag", ["--max-batch", "--threads"])
def test_sizes_must_be_positive(flag, capsys):
    with pytest.raises(SystemExit) as info:
        main(["serve", "run", flag, "0"])
    assert info.value.code == 2 and f"argument {flag}" in capsys.readouterr().err


@pytest.mark.parametrize(("text", "message"), [
    ('target = "run"\nport = "7600"\n', "port = '7600': expected an integer 0..65535"),
    ('target = "run"\nmax_dealy_ms = 1\n', "max_dealy_ms: unknown key; known: target,"),
    ('target = "g.toml"\nhandler = "graph"\n', "--handler graph needs --units"),
    ('handler = "heads"\n', "TARGET is required"),
])
def test_config_file_mistakes_are_one_line(tmp_path, text, message, capsys):
    config = tmp_path / "serve.toml"
    config.write_text(text)
    assert main(["serve", "--config", str(config)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_an_option_given_overrides_the_config_file(tmp_path, capsys):
    config = tmp_path / "serve.toml"
    config.write_text('target = "run"\nmode = "server-only"\n')
    # the file's mode is read: it does not apply to the graph handler the option picks
    assert main(["serve", "--config", str(config), "--handler", "graph", "--units", "a"]) == 2
    assert "--mode: applies to --handler heads, not graph" in capsys.readouterr().err
    # and the option's target replaces the file's
    assert main(["serve", str(tmp_path / "other"), "--config", str(config)]) == 2
    assert "other" in capsys.readouterr().err


def test_config_check_knows_serve_files(tmp_path, capsys):
    config = tmp_path / "serve.toml"
    config.write_text('handler = "calf"\nport = 0\n')
    assert main(["config", "check", str(config)]) == 0
    assert "ok (serve)" in capsys.readouterr().out
