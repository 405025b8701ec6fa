"""The console scripts' shared parsing and logging helpers (qball_common.cliargs): a bad
value is refused with one line and exit code 2, --help gives 0, and a main() called from
Python leaves the root logger as it found it."""
from __future__ import annotations

import logging

import pytest

from qball_common import cliargs as ca


def _parser() -> ca.OneLineParser:
    p = ca.OneLineParser(prog="qball-example")
    p.add_argument("--instance", type=ca.instance, default=0)
    p.add_argument("--speed", type=ca.speed_factor, default=1.0)
    return p


def test_parse_or_code_returns_the_namespace_for_good_arguments():
    args = ca.parse_or_code(_parser(), ["--instance", "3", "--speed", "max"])
    assert not isinstance(args, int)
    assert args.instance == 3 and args.speed == float("inf")


@pytest.mark.parametrize("argv, what", [
    (["--instance", "70000"], "--instance"),
    (["--speed", "0"], "--speed"),
    (["--no-such-option"], "unrecognized arguments"),
])
def test_parse_or_code_gives_2_and_one_line_naming_the_argument(argv, what, capsys):
    assert ca.parse_or_code(_parser(), argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("qball-example: error:") and what in err[0]


def test_parse_or_code_gives_0_after_help(capsys):
    assert ca.parse_or_code(_parser(), ["--help"]) == 0
    assert "--instance" in capsys.readouterr().out


class _AddField(logging.Filter):
    def filter(self, record):
        record.sim_t = 1.25
        return True


def test_stderr_logging_formats_through_the_filter_and_restores_the_root_logger(capsys):
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    with ca.stderr_logging("INFO", "t=%(sim_t).3fs %(levelname)s %(message)s", _AddField()):
        assert root.level == logging.INFO
        logging.getLogger("qball.example").info("hello")
        logging.getLogger("qball.example").debug("not shown")
    assert root.handlers == handlers and root.level == level
    err = capsys.readouterr().err
    assert "t=1.250s INFO hello" in err and "not shown" not in err


def test_stderr_logging_restores_the_root_logger_when_the_block_raises():
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    with pytest.raises(RuntimeError):
        with ca.stderr_logging("DEBUG", "%(message)s"):
            raise RuntimeError("boom")
    assert root.handlers == handlers and root.level == level
