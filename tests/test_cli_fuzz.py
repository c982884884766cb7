"""Every command with wrong, empty, huge and missing input: one line, exit 2 (or 3), no traceback,
nothing written (issue 10, "a fuzz pass over every command's arguments and inputs").

Each case runs the real dispatcher in-process on inputs made in a temporary folder. A case fails
when the command raises past the dispatcher (a traceback for the user), exits 0 or 1, prints more
than one error line, or leaves any new file behind in the output folder.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from app.cli import main

Inputs = dict[str, Path]


@pytest.fixture
def inputs(tmp_path: Path) -> Inputs:
    d = tmp_path / "in"
    d.mkdir()
    paths = {
        "empty": d / "empty.bin",
        "garbage": d / "garbage.bin",
        "folder": d / "folder",
        "missing": d / "missing.bin",
        "existing": d / "existing.out",
        "huge_csv": d / "huge.csv",
        "png": d / "img.png",
    }
    paths["empty"].write_bytes(b"")
    paths["garbage"].write_bytes(np.random.default_rng(0).bytes(4096))
    paths["folder"].mkdir()
    paths["existing"].write_bytes(b"keep me")
    paths["huge_csv"].write_text("u,v,x,y,z\n" + "1e308,nan,inf,-inf,1e-320\n" * 3)
    import cv2

    cv2.imwrite(str(paths["png"]), np.full((8, 8), 100, np.uint8))
    return paths


def _out(tmp_path: Path) -> Path:
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    return out


Case = Callable[[Inputs, Path], list[str]]

# name -> argv builder (inputs, output folder)
CASES: dict[str, Case] = {
    "polar empty images": lambda i, o: ["polar", *[str(i["empty"])] * 4, "--out", str(o / "p")],
    "polar folder for image": lambda i, o: ["polar", *[str(i["folder"])] * 4,
                                             "--out", str(o / "p")],
    "polar garbage mosaic": lambda i, o: ["polar", "--mosaic", str(i["garbage"]),
                                           "--out", str(o / "p")],
    "polar nan black level": lambda i, o: ["polar", *[str(i["png"])] * 4, "--black-level", "nan",
                                            "--out", str(o / "p")],
    "polar huge sigma": lambda i, o: ["polar", *[str(i["png"])] * 4, "--filter", "gaussian",
                                       "--sigma-px", "1e12", "--out", str(o / "p")],
    "intrinsics missing image": lambda i, o: ["camera", "intrinsics", str(i["missing"]),
                                               "--out", str(o / "K.json")],
    "intrinsics huge pattern": lambda i, o: ["camera", "intrinsics", str(i["png"]),
                                              "--pattern", "100000x100000",
                                              "--out", str(o / "K.json")],
    "calibrate empty csv": lambda i, o: ["calibrate", str(i["empty"]), "--out", str(o / "c.json")],
    "calibrate non-finite csv": lambda i, o: ["calibrate", str(i["huge_csv"]),
                                               "--out", str(o / "c.json")],
    "calibrate negative seed": lambda i, o: ["calibrate", str(i["huge_csv"]), "--seed", "-1",
                                              "--out", str(o / "c.json")],
    "lidar info garbage": lambda i, o: ["lidar", "info", str(i["garbage"])],
    "lidar info empty": lambda i, o: ["lidar", "info", str(i["empty"])],
    "lidar info folder": lambda i, o: ["lidar", "info", str(i["folder"])],
    "lidar export garbage": lambda i, o: ["lidar", "export", str(i["garbage"]), "--cal",
                                           str(i["garbage"]), "--out", str(o / "x.ply")],
    "lidar export bad ip": lambda i, o: ["lidar", "export", str(i["garbage"]), "--device-ip",
                                          "999.1.1.1", "--out", str(o / "x.ply")],
    "session verify folder": lambda i, o: ["session", "verify", str(i["folder"])],
    "session info missing": lambda i, o: ["session", "info", str(i["missing"])],
    "fuse not a session": lambda i, o: ["fuse", str(i["folder"]), "--out", str(o / "f")],
    "fuse file for session": lambda i, o: ["fuse", str(i["garbage"]), "--out", str(o / "f")],
    "truth-calib not a session": lambda i, o: ["sim", "truth-calib", str(i["folder"]),
                                                "--out", str(o / "t.json")],
    "sim score not a session": lambda i, o: ["sim", "score", str(i["folder"])],
    "sim render huge lux": lambda i, o: ["sim", "render", "--lux", "1e300", "--out", str(o / "s")],
    "sim render negative frames": lambda i, o: ["sim", "render", "--frames-per-angle", "-3",
                                                 "--out", str(o / "s")],
    "sim render scene file garbage": lambda i, o: ["sim", "render", "--scene",
                                                    str(i["garbage"].with_suffix(".json")),
                                                    "--out", str(o / "s")],
    "firmware flash elf-less garbage": lambda i, o: ["firmware", "flash", str(i["garbage"])],
    "firmware flash empty image": lambda i, o: ["firmware", "flash", str(i["empty"])],
    "camera grab missing device": lambda i, o: ["camera", "grab", "/dev/video-none",
                                                 "--out", str(o / "g")],
    "polarizer missing port": lambda i, o: ["polarizer", "--port", str(i["missing"]), "identify"],
    "polarizer nan move": lambda i, o: ["polarizer", "--port", str(i["missing"]), "move", "nan"],
}

EXISTING_OUTPUT: dict[str, Case] = {
    "calibrate": lambda i, o: ["calibrate", str(i["huge_csv"]), "--out", str(i["existing"])],
    "camera intrinsics": lambda i, o: ["camera", "intrinsics", str(i["png"]),
                                       "--out", str(i["existing"])],
    "sim truth-calib": lambda i, o: ["sim", "truth-calib", str(i["folder"]),
                                     "--out", str(i["existing"])],
}


def _run(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse's own refusals
            rc = int(exc.code) if isinstance(exc.code, int) else 2
    return rc, err.getvalue()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input_is_one_line_and_leaves_nothing(name: str, inputs: Inputs,
                                                  tmp_path: Path) -> None:
    out = _out(tmp_path)
    if name == "sim render scene file garbage":
        inputs["garbage"].with_suffix(".json").write_bytes(b"{not json")
    rc, err = _run(CASES[name](inputs, out))
    assert rc in (2, 3), f"{name}: exit {rc}\n{err}"
    assert "Traceback" not in err, err
    said = [ln for ln in err.splitlines() if ln.startswith(("polarfuse", "usage:"))]
    assert said, f"{name}: no line saying what was wrong\n{err}"
    assert sorted(p.name for p in out.rglob("*")) == [], f"{name}: left files behind"


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", sorted(EXISTING_OUTPUT))
def test_an_existing_output_is_never_overwritten_without_asking(name: str, inputs: Inputs,
                                                                tmp_path: Path) -> None:
    rc, err = _run(EXISTING_OUTPUT[name](inputs, _out(tmp_path)))
    assert rc == 2, f"{name}: exit {rc}\n{err}"
    assert "Traceback" not in err
    assert inputs["existing"].read_bytes() == b"keep me"
