"""A command's `--config` schema and its flags name the same options: a key without a flag
(or a flag without a key) would be settable one way only."""

from __future__ import annotations

import argparse

import pytest


def _dests(parser: argparse.ArgumentParser) -> set[str]:
    return {a.dest for a in parser._actions if a.dest not in ("help", "config")}


def test_serve_schema_keys_are_its_options():
    from trainer.commands import serve

    p = argparse.ArgumentParser()
    serve.add_arguments(p)
    assert _dests(p) - {"_flags_given"} == set(serve.SERVE_SCHEMA.table.names())


def test_calf_train_schema_keys_are_its_flags():
    from trainer.commands import calf

    p = argparse.ArgumentParser()
    calf.add_arguments(p)
    train = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    parser = train.choices["train"]
    assert _dests(parser) - {"_flags_given"} == set(calf.TRAIN_SCHEMA.table.names())


@pytest.mark.parametrize("flag", ["--filter", "--crop"])
def test_train_preprocess_flags_have_schema_keys(flag):
    from trainer.config import TRAIN_SCHEMA

    assert flag.lstrip("-") in TRAIN_SCHEMA.table.names()
