"""The published JSON Schemas, and every message a running daemon sends or answers against them."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest

from ringlocd.cli import main as cli_main
from ringlocd.errors import ConfigError
from ringlocd.modes import MODES
from ringlocd.schema import SCHEMA_FILES, STATES, json_schema

from .daemon_util import DaemonProcess, client, endpoint, get_json

ROOT = Path(__file__).parents[1]
NAMES = ("poses", "health", "latency", "mode")


@functools.cache
def _validator(name: str) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(json_schema(name))  # read once, not per message


def validate(name: str, doc: object) -> None:
    """Raise unless ``doc`` is a valid ``name`` message (used by the daemon tests' helpers)."""
    _validator(name).validate(doc)


def test_every_schema_is_valid_and_agrees_with_the_code_it_describes() -> None:
    assert set(SCHEMA_FILES) == {f"ringloc.{n}/1" for n in NAMES}
    for name in NAMES:
        schema = json_schema(name)
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema["properties"]["schema"]["const"] == f"ringloc.{name}/1"
    # The facts the schemas repeat are the code's: the mode table and the health states.
    assert json_schema("poses")["properties"]["mode"]["enum"] == list(MODES)
    assert json_schema("mode")["properties"]["mode"]["enum"] == list(MODES)
    assert json_schema("health")["properties"]["mode"]["enum"] == list(MODES)
    assert json_schema("health")["properties"]["state"]["enum"] == list(STATES)
    with pytest.raises(ConfigError, match="no message schema 'bogus'"):
        json_schema("bogus")


def test_ringlocd_schema_prints_one(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["schema", "poses"]) == 0
    assert json.loads(capsys.readouterr().out) == json_schema("poses")


@pytest.mark.slow
def test_a_running_daemon_speaks_its_schemas_and_the_example_reads_it() -> None:
    d = DaemonProcess("sim://?seed=31&rings=2&distractors=1&tilt_deg=15&clock=virtual")
    try:
        d.wait_ready()
        with client(d.port) as s:
            for leaf in ("health", "latency", "mode", "mode?set=static_fast"):
                doc, err = get_json(s, f"ringloc/cam0/{leaf}")
                assert err is None and doc is not None
                validate(leaf.split("?")[0], doc)
        script = str(ROOT / "examples" / "subscriber.py")
        example = subprocess.run(
            [sys.executable, script, "--connect", endpoint(d.port), "--count", "3"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert example.returncode == 0, example.stderr
        lines = example.stdout.strip().splitlines()
        assert len(lines) == 3 and all(ln.startswith("cam0 frame ") for ln in lines)
        assert all(ln.count("ring ") == 2 and "r95" in ln for ln in lines)
    finally:
        d.terminate()
