"""One cache of rendered sessions for the whole test run: each parameter set rendered once.

``rendered(scene, seed=..., frames_per_angle=..., lux=..., pose=..., **opts)`` takes the
arguments of :func:`app.simrender.render_session` and returns the session folder. The first
caller renders it; every later caller, in this process or in another pytest-xdist worker of the
same run, gets the same folder. Workers share one folder beside their own temporary roots and
take a file lock per parameter set, so two workers asking at once render it once: the second
waits for the first.

The folder is shared: a test must not change it (copy it first, as ``shutil.copytree`` does).
Each call checks that the files are still as rendered (names, sizes, modification times) and
fails naming the first that changed, so a test that writes into a shared session is caught at
the next use rather than leaving another test to fail for no reason of its own.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import pytest

_root: Path | None = None
_STAMP = "files.json"  # beside the session: its files as rendered, and the render's summary


def shared_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The cache folder of this run: one for all xdist workers, none shared with other runs.

    An xdist worker's temporary root is ``<run's root>/popen-gwN``, so the run's root is its
    parent; without xdist the process's own root is the run's.
    """
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    root = base / "renders"
    root.mkdir(exist_ok=True)
    return root


def use_root(root: Path) -> None:
    """Set the cache folder (``tests/conftest.py`` does, once per session)."""
    global _root
    _root = root


def _key(params: dict[str, Any]) -> str:
    scene = str(params["scene"])
    blob = {k: (str(v) if isinstance(v, os.PathLike) else v) for k, v in params.items()}
    if scene.endswith(".json"):  # a scene file: its text is part of what is rendered
        blob["scene_text"] = Path(scene).read_text()
    digest = hashlib.sha256(json.dumps(blob, sort_keys=True, default=repr).encode()).hexdigest()
    return f"{Path(scene).stem}-s{params['seed']}-f{params['frames_per_angle']}-{digest[:12]}"


def _listing(session: Path) -> dict[str, list[int]]:
    return {p.relative_to(session).as_posix(): [p.stat().st_size, p.stat().st_mtime_ns]
            for p in sorted(session.rglob("*")) if p.is_file()}


def _render(folder: Path, params: dict[str, Any]) -> None:
    from app.simrender import render_session

    work = folder.with_name(folder.name + ".part")
    shutil.rmtree(work, ignore_errors=True)  # what a render that failed earlier left
    work.mkdir()
    summary = render_session(work / "session", **params)
    (work / _STAMP).write_text(json.dumps({"files": _listing(work / "session"),
                                           "summary": summary}, default=repr))
    work.rename(folder)


def _stamp(scene: str, *, seed: int, frames_per_angle: int, lux: float | None,
           pose: int | None, opts: dict[str, Any]) -> tuple[Path, dict[str, Any]]:
    if _root is None:
        raise RuntimeError("tests.renders: no cache folder (tests/conftest.py sets it)")
    bad = {"out", "overwrite", "on_event"} & set(opts)
    if bad:
        raise ValueError(f"rendered: {sorted(bad)} cannot be shared")
    from sim.bench import default_cal_path

    # The default table, named or not, is one render.
    if "cal" in opts and (opts["cal"] is None or Path(opts["cal"]) == default_cal_path()):
        del opts["cal"]
    params = {"scene": scene, "seed": seed, "frames_per_angle": frames_per_angle, "lux": lux,
              "pose": pose, **opts}
    folder = _root / _key(params)
    with open(_root / f"{folder.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not folder.is_dir():
            _render(folder, params)
    stamp = json.loads((folder / _STAMP).read_text())
    now = _listing(folder / "session")
    if now != stamp["files"]:
        changed = sorted(set(now.items()) ^ set(stamp["files"].items()))[0][0]
        pytest.fail(f"shared rendered session {folder / 'session'} was changed ({changed}): "
                    "copy it before writing into it", pytrace=False)
    return folder / "session", stamp["summary"]


def rendered(scene: str, *, seed: int = 0, frames_per_angle: int = 4, lux: float | None = None,
             pose: int | None = None, **opts: Any) -> Path:
    """The session ``render_session(scene=scene, seed=seed, ...)`` writes, rendered once a run.

    Parameters
    ----------
    scene : a built-in scene name or a ``.json`` scene file.
    seed, frames_per_angle, lux, pose : as :func:`app.simrender.render_session`'s.
    **opts : any other keyword of ``render_session`` (``dark_frames``, ``faults``, ...); not
        ``out``, ``overwrite`` or ``on_event``.

    Returns
    -------
    The session folder, shared: read it, or copy it before changing anything.
    """
    return _stamp(scene, seed=seed, frames_per_angle=frames_per_angle, lux=lux, pose=pose,
                  opts=dict(opts))[0]


def rendered_summary(scene: str, *, seed: int = 0, frames_per_angle: int = 4,
                     lux: float | None = None, pose: int | None = None,
                     **opts: Any) -> dict[str, Any]:
    """The summary ``render_session`` returned for :func:`rendered`'s session (same arguments)."""
    return _stamp(scene, seed=seed, frames_per_angle=frames_per_angle, lux=lux, pose=pose,
                  opts=dict(opts))[1]
