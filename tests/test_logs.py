"""appliance.logs: readable stderr with fields, the journal (through systemd-python's handler) when present."""
from __future__ import annotations

import io
import logging
from pathlib import Path

import pytest

from appliance.logs import fields, setup_logging


@pytest.fixture(autouse=True)
def restore_root():
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    for h in root.handlers[:]:
        if h not in handlers:
            root.removeHandler(h)
    root.setLevel(level)


def test_stderr_when_no_journal(tmp_path: Path):
    out = io.StringIO()
    kind = setup_logging("INFO", stream=out, journal_socket=str(tmp_path / "no-journal"))
    assert kind == "stderr"
    log = logging.getLogger("drivers.v4l2")
    log.warning("camera lost", extra=fields(camera="array0/cam2", frame=1041))
    log.debug("not shown")
    line = out.getvalue().rstrip("\n")
    assert "\n" not in line
    assert line.endswith(" WARNING drivers.v4l2: camera lost [camera=array0/cam2 frame=1041]")


def test_setup_twice_does_not_double_lines(tmp_path: Path):
    out = io.StringIO()
    setup_logging(stream=out, target="stderr")
    setup_logging(stream=out, target="stderr")
    logging.getLogger("x").info("once")
    assert out.getvalue().count("once") == 1


def test_journal_gets_structured_fields(tmp_path: Path):
    journal = tmp_path / "journal.socket"
    journal.touch()          # only its existence is looked at
    sent = []
    kind = setup_logging("INFO", journal_socket=str(journal),
                         sender=lambda MESSAGE, **kw: sent.append((MESSAGE, kw)))
    assert kind == "journal"
    logging.getLogger("appliance.service.daemon").error("frame set late", extra=fields(camera="cam0", frame=7))
    (message, kw), = sent
    assert message == "frame set late"
    assert (kw["CAMERA"], kw["FRAME"], kw["PRIORITY"], kw["LOGGER"], kw["SYSLOG_IDENTIFIER"]) == (
        "cam0", 7, "3", "appliance.service.daemon", "easyvis-appliance")


def test_bad_field_name_and_target():
    with pytest.raises(ValueError, match=r"^log field '2cam' is not a valid journal field name"):
        fields(**{"2cam": 1})
    with pytest.raises(ValueError, match=r"^log target 'syslog' is not auto, journal or stderr$"):
        setup_logging(target="syslog")
