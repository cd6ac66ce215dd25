"""``ringlocd verify``: a phantom that passes, one built 0.5 mm off that fails, bad files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ringlocd.cli import main as cli_main
from ringlocd.errors import ConfigError
from ringlocd.phantom import assign, load_phantom, rigid_fit, verify_constellations

PLATE = {
    "schema": "ringloc.phantom/1",
    "name": "plate-4",
    "tolerance_mm": 0.1,
    "rings": [
        {"id": "A", "centre_mm": [0, 0, 0]},
        {"id": "B", "centre_mm": [80, 0, 0]},
        {"id": "C", "centre_mm": [80, 60, 0]},
        {"id": "D", "centre_mm": [0, 45, 0]},
    ],
}


def _write(tmp_path: Path, name: str, doc: object) -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


def _verify(capsys: pytest.CaptureFixture[str], rendered: Path, claimed: Path) -> tuple[int, dict]:  # type: ignore[type-arg]
    source = f"sim://?phantom={rendered}&tilt_deg=25&distance_mm=430&surround=0&clock=virtual"
    rc = cli_main(
        ["verify", "--source", source, "--phantom", str(claimed), "--frames", "3", "--json"]
    )
    return rc, json.loads(capsys.readouterr().out)


def test_the_simulated_phantom_passes(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    plate = _write(tmp_path, "plate.json", PLATE)
    rc, doc = _verify(capsys, plate, plate)
    assert rc == 0 and doc["passed"]
    names = [ln["name"] for ln in doc["lines"]]
    assert names.count("rigid fit") == 1 and sum(n.startswith("distance") for n in names) == 6
    assert all(
        abs(ln["value"]["worst_mm"]) < 0.15 for ln in doc["lines"] if "distance" in ln["name"]
    )


def test_a_phantom_built_half_a_millimetre_off_fails(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    plate = _write(tmp_path, "plate.json", PLATE)
    off = json.loads(json.dumps(PLATE))
    off["rings"][1]["centre_mm"] = [80.5, 0, 0]  # ring B's file says 0.5 mm more than it is
    claimed = _write(tmp_path, "off.json", off)
    rc, doc = _verify(capsys, plate, claimed)
    assert rc == 1 and not doc["passed"]
    failed = {ln["name"] for ln in doc["lines"] if ln["status"] == "fail"}
    # B moved along A-B: that pair is 0.5 mm off, B-D 0.44 mm; B-C hardly changes (0.5 mm across
    # it), and the pairs without B not at all.
    assert {"distance A-B", "distance B-D"} <= failed
    assert not {"distance A-C", "distance A-D", "distance C-D", "distance B-C"} & failed


def test_the_assignment_does_not_depend_on_the_order_found() -> None:
    plate = load_phantom_from(PLATE)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    seen = plate.centres @ rot.T + [10.0, -20.0, 400.0]
    shuffled = seen[[2, 0, 3, 1]]
    match = assign(plate, shuffled)
    assert match is not None and match[0] == (1, 3, 0, 2) and match[1] < 1e-9
    assert rigid_fit(plate.centres, seen)[2] < 1e-9
    assert assign(plate, seen[:3]) is None
    lines = verify_constellations(plate, [seen, seen[:3]])
    assert lines[0].name == "every ring located" and lines[0].status == "fail"


def load_phantom_from(doc: dict) -> object:  # type: ignore[type-arg]
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        return load_phantom(_write(Path(d), "p.json", doc))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"schema": "x"}, "'schema' must be"),
        ({"rings": PLATE["rings"][:2]}, "3 to 6 rings"),
        ({"rings": [*PLATE["rings"][:3], {"id": "A", "centre_mm": [0, 90, 0]}]}, "unique"),
        ({"rings": [*PLATE["rings"][:3], {"id": "D", "centre_mm": [5, 5, 0]}]}, "apart"),
        ({"rings": [*PLATE["rings"][:3], {"id": "D", "centre_mm": [0, "x", 0]}]}, "3 numbers"),
    ],
)
def test_a_bad_phantom_file_is_named(tmp_path: Path, change: dict, message: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(ConfigError, match=message):
        load_phantom(_write(tmp_path, "bad.json", PLATE | change))
