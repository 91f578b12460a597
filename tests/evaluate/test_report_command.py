"""The report records the command line it was made by, however the CLI was started."""

import sys

import pytest

from ravla.evaluate.report import cli_command


@pytest.mark.parametrize("argv0", ["/venv/bin/ravla", "/src/ravla/cli.py", "/src/ravla/__main__.py"])
def test_the_cli_command_line_is_recorded(monkeypatch, argv0):
    monkeypatch.setattr(sys, "argv", [argv0, "compose", "configs/a b.yaml", "-o", "pretrain.steps=4"])
    assert cli_command() == "ravla compose 'configs/a b.yaml' -o pretrain.steps=4"


def test_a_python_caller_is_not_a_command_line(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["/src/other/__main__.py", "x"])
    assert cli_command() is None
