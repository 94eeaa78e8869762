"""Interrupted runs: a killed run leaves no corrupt output; the re-run restarts cleanly.

The CLI runs in a subprocess on an analytic capture that takes a few seconds and is killed at
several moments: SIGKILL early, mid-run and between two renames of the publishing (started
through tests/io/_slow_publish.py, which sleeps before each rename); SIGTERM and SIGINT mid-run and
while publishing. "Mid-run" is a run held by tests/_held_run.py once part of its outputs are
staged, not a guess of how long a run takes. The rule under test (vilma_opt/io/atomic.py):
report.json present = the set is complete and from one run; a dead run leaves only hidden
``.staging-*`` folders, which the next run removes (never a live run's).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

import vilma_opt
from vilma_opt.io import atomic, write_capture
from vilma_opt.io.atomic import StagedOutputDir, atomic_path, read_owner, remove_stale
from vilma_opt.testing.analytic import Motion, analytic_capture, device_sets, small_device

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals and fork")

DEVICE = small_device(601)
SETS = device_sets(DEVICE)
REFINE_FILES = {"theta.csv", "report.json", "config.toml", "cloud.ply"}  # at least these
REFINE_HELD_AT = "cloud.laz"  # refine stages its theta files, then its clouds: held in between
ONE_LINE = "vilma-opt: interrupted; no output was published"
MOTION = Motion(knots=((0.0, 2 * math.pi * 0.9), (3.0, 2 * math.pi * 0.7)), mass_wobble=0.15)


# ------------------------------------------------------------------------------------ helpers


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    root = str(Path(vilma_opt.__file__).resolve().parents[1])  # the vilma_opt these tests import
    env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
    return env | extra


SLOW_PUBLISH = Path(__file__).with_name("_slow_publish.py")
HELD_RUN = Path(__file__).parents[1] / "_held_run.py"


def _start(
    *args: str,
    pause_publish_s: float | None = None,
    hold: tuple[str, Path] | None = None,
    **env: str,
) -> subprocess.Popen:
    """The CLI in a subprocess; with ``pause_publish_s``, each rename of the publishing waits;
    with ``hold=(name, marker)``, the run writes ``marker`` when it first names output ``name``
    and waits there for a signal (tests/_held_run.py)."""
    if pause_publish_s is not None:
        command = [sys.executable, str(SLOW_PUBLISH), str(pause_publish_s), *args]
    elif hold is not None:
        command = [sys.executable, str(HELD_RUN), hold[0], str(hold[1]), *args]
    else:
        command = [sys.executable, "-m", "vilma_opt.cli.main", *args]
    return subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(**env),
        # A test runner may ignore SIGINT (jobs started with &); the CLI respects an inherited
        # "ignore", so give the child the default disposition.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # noqa: PLW1509 - no threads here
    )


def _refine(capture: Path, out: Path, **kwargs) -> subprocess.Popen:
    return _start("refine", str(capture), "--out", str(out), *SETS, **kwargs)


def _finish(proc: subprocess.Popen, timeout: float = 120) -> tuple[int, str, str]:
    stdout, stderr = proc.communicate(timeout=timeout)
    return proc.returncode, stdout, stderr


def _wait_for(pred, proc: subprocess.Popen, timeout: float = 60.0, what: str = "") -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        if proc.poll() is not None:
            pytest.fail(f"the run ended (rc {proc.returncode}) before {what}: {proc.stderr.read()}")
        time.sleep(0.005)
    proc.kill()
    pytest.fail(f"timed out waiting for {what}")


def _kill(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> tuple[int, str, str]:
    proc.send_signal(sig)
    return _finish(proc)  # waits: the dead child is reaped, not a zombie


def _held(proc: subprocess.Popen, hold: tuple[str, Path], out: Path, staged: str) -> None:
    """Wait until the run is held mid-run: output ``staged`` written to its staging folder, the
    output it is held at not yet."""
    name, marker = hold
    _wait_for(marker.exists, proc, what="the run to be held mid-run")
    [stage] = _staging(out)
    assert staged in os.listdir(stage) and name not in os.listdir(stage)


def _staging(out: Path) -> list[Path]:
    return sorted(out.glob(".staging-*"))


def _inodes(out: Path) -> dict[str, int]:
    """{name: inode} of the non-hidden files (a file removed while listing is left out)."""
    inodes = {}
    for entry in os.scandir(out):
        if not entry.name.startswith("."):
            try:
                inodes[entry.name] = entry.stat().st_ino
            except FileNotFoundError:
                pass
    return inodes


def _owned_stagings(out: Path) -> int:
    return sum((p / atomic.OWNER_FILE).exists() for p in _staging(out))


def _hidden(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name.startswith("."))


def _visible(out: Path) -> dict[str, str]:
    """{name: sha256} of the folder's non-hidden files."""
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(out.iterdir())
        if not p.name.startswith(".") and p.is_file()
    }


def _is_timing(key: str) -> bool:
    """Keys whose values differ between two runs of the same input (wall times, memory peaks)."""
    return key.startswith(("seconds", "timing")) or "rss" in key


def _without_timings(value):
    if isinstance(value, dict):
        return {k: _without_timings(v) for k, v in value.items() if not _is_timing(k)}
    if isinstance(value, list):
        return [_without_timings(v) for v in value]
    return value


def _assert_same_run(out: Path, reference: Path) -> None:
    """theta.csv bytes equal, report.json equal but for timings, the same file set."""
    assert (out / "theta.csv").read_bytes() == (reference / "theta.csv").read_bytes()
    assert _without_timings(json.loads((out / "report.json").read_text())) == _without_timings(
        json.loads((reference / "report.json").read_text())
    )
    assert set(_visible(out)) == set(_visible(reference))


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# ------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def captures(tmp_path_factory) -> dict[str, Path]:
    """Two captures that refine in about 3 s each (X and a different noise draw Y)."""
    d = tmp_path_factory.mktemp("captures")
    paths = {}
    for name, seed in (("x", 8), ("y", 9)):
        (d / name).mkdir()
        paths[name] = d / name / "capture.npz"
        write_capture(
            paths[name],
            analytic_capture(MOTION, 3.0, device=DEVICE, noise_m=0.002, seed=seed).capture,
        )
    return paths


@pytest.fixture(scope="module")
def baseline(captures, tmp_path_factory) -> Path:
    """An uninterrupted refine of capture X."""
    out = tmp_path_factory.mktemp("baseline") / "out"
    rc, _, stderr = _finish(_refine(captures["x"], out))
    assert rc == 0, stderr
    assert REFINE_FILES <= set(_visible(out)) and _hidden(out) == []
    return out


# ------------------------------------------------------------------------------------ SIGKILL


def test_sigkill_early_and_mid_run_keeps_previous_output(tmp_path, captures, baseline):
    out = _copy(baseline, tmp_path / "out")
    before = _visible(out)
    # Early: as soon as the run has created its staging folder.
    proc = _refine(captures["y"], out)
    _wait_for(lambda: _owned_stagings(out) == 1, proc, what="the staging folder")
    assert _kill(proc)[0] == -signal.SIGKILL
    [first] = _staging(out)
    assert read_owner(first)["pid"] == proc.pid  # pid, host and start time are recorded
    assert _visible(out) == before and _hidden(out) == [first.name]
    # Mid-run: the next run (which has removed the dead run's folder), held with files staged.
    hold = (REFINE_HELD_AT, tmp_path / "held")
    proc = _refine(captures["y"], out, hold=hold)
    _held(proc, hold, out, staged="theta.csv")
    assert not first.exists()
    assert _kill(proc)[0] == -signal.SIGKILL
    assert _visible(out) == before  # the earlier complete output, untouched
    [second] = _staging(out)
    assert _hidden(out) == [second.name] and read_owner(second)["pid"] == proc.pid
    # (The re-run after a kill: test_sigkill_while_publishing_never_looks_complete.)


def test_sigkill_while_publishing_never_looks_complete_and_rerun_restarts(
    tmp_path, captures, baseline
):
    out = _copy(baseline, tmp_path / "out")
    old = _inodes(out)
    proc = _refine(captures["y"], out, pause_publish_s=0.3)
    _wait_for(
        lambda: any(_inodes(out).get(n) not in (None, i) for n, i in old.items()),
        proc,
        what="the first rename",
    )
    _kill(proc)
    # Killed between two renames: some files new, the others old, and no report.json, so the
    # folder does not look complete.
    new = _inodes(out)
    assert "report.json" not in new
    renamed = {n for n in new if new[n] != old[n]}
    assert renamed and set(new) - renamed  # a mix ...
    assert all(
        (out / n).read_bytes() != (baseline / n).read_bytes()
        for n in renamed & {"theta.csv", "cloud.ply"}
    )
    assert set(new) == set(old) - {"report.json"}  # ... without its marker
    assert [p.name for p in _staging(out)] == _hidden(out) and len(_hidden(out)) == 1

    rc, _, stderr = _finish(_refine(captures["x"], out))
    assert rc == 0, stderr
    assert _hidden(out) == []
    _assert_same_run(out, baseline)


# ------------------------------------------------------------------------------------ SIGTERM / SIGINT


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_sigterm_and_sigint_unwind_like_ctrl_c(tmp_path, captures, baseline, sig, code):
    out = _copy(baseline, tmp_path / "out")
    before = _visible(out)
    hold = (REFINE_HELD_AT, tmp_path / "held")
    proc = _refine(captures["y"], out, hold=hold)
    _held(proc, hold, out, staged="theta.csv")
    rc, _, stderr = _kill(proc, sig)
    assert rc == code
    assert stderr.splitlines() == [ONE_LINE]
    assert _hidden(out) == []  # staging removed
    assert _visible(out) == before  # nothing published


@pytest.mark.slow
def test_sigterm_while_publishing_completes_the_set_then_exits_143(tmp_path, captures, baseline):
    out = _copy(baseline, tmp_path / "out")
    inodes = {p.name: p.stat().st_ino for p in out.iterdir()}
    proc = _refine(captures["y"], out, pause_publish_s=0.1)
    _wait_for(lambda: not (out / "report.json").exists(), proc, what="publishing")
    rc, _, stderr = _kill(proc, signal.SIGTERM)
    # The signal is held back during the renames: the new set is complete, then the run stops.
    assert rc == 143
    assert stderr.splitlines() == [
        "vilma-opt: interrupted; outputs published before the signal are complete"
    ]
    assert set(_visible(out)) == set(_visible(baseline)) and _hidden(out) == []
    assert all(p.stat().st_ino != inodes[p.name] for p in out.iterdir())  # every file is new
    assert (out / "theta.csv").read_bytes() != (baseline / "theta.csv").read_bytes()


# ------------------------------------------------------------------------------------ concurrency


def _forked(out: Path, body) -> int:
    """Run ``body(out)`` in a forked child that then dies by SIGKILL; return its (dead) pid."""
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            body(out)
        finally:
            os.kill(os.getpid(), signal.SIGKILL)
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
    return pid


def _dead_staging(out: Path) -> None:
    stage = StagedOutputDir(out)
    stage.path("theta.csv").write_text("t,theta\n")


def _dead_partial(out: Path) -> None:
    with atomic_path(out / "notes.csv") as tmp:
        tmp.write_text("half")
        os.kill(os.getpid(), signal.SIGKILL)


def test_a_live_runs_staging_is_kept_and_dead_ones_removed(tmp_path, captures):
    out = tmp_path / "out"
    with StagedOutputDir(out) as live:  # this process: alive, concurrently "running"
        live.path("mine.txt").write_text("live run\n")
        _forked(out, _dead_staging)
        _forked(out, _dead_partial)
        dead = set(_hidden(out)) - {live.staging_dir.name}
        assert len(dead) == 2 and any(".partial" in n for n in dead)
        rc, _, stderr = _finish(_refine(captures["x"], out))
        assert rc == 0, stderr
        assert _hidden(out) == [live.staging_dir.name]  # the dead ones gone, the live one kept
        assert (live.staging_dir / "mine.txt").exists()
        assert REFINE_FILES <= set(_visible(out))
    assert (out / "mine.txt").read_text() == "live run\n" and _hidden(out) == []


def test_publishing_waits_for_another_publish_in_the_same_folder(tmp_path):
    import fcntl
    import threading

    out = tmp_path / "out"
    stage = StagedOutputDir(out)
    stage.path("report.json").write_text("{}")
    fd = os.open(out, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)  # another run is between its renames
    worker = threading.Thread(target=stage.__exit__, args=(None, None, None))
    worker.start()
    time.sleep(0.3)
    assert not (out / "report.json").exists()
    os.close(fd)
    worker.join(10)
    assert (out / "report.json").exists() and _hidden(out) == []


@pytest.mark.slow
def test_two_concurrent_runs_in_one_folder_publish_one_consistent_set(tmp_path, captures, baseline):
    out = tmp_path / "out"
    procs = [_refine(captures[name], out) for name in ("x", "y")]
    for proc in procs:
        rc, _, stderr = _finish(proc)
        assert rc == 0, stderr  # neither removed the other's staging folder
    assert _hidden(out) == [] and set(_visible(out)) == set(_visible(baseline))
    same = [
        (out / n).read_bytes() == (baseline / n).read_bytes() for n in ("theta.csv", "cloud.ply")
    ]
    report_same = _without_timings(
        json.loads((out / "report.json").read_text())
    ) == _without_timings(json.loads((baseline / "report.json").read_text()))
    assert same in ([True, True], [False, False]) and report_same == same[0]  # all X's or all Y's


# ------------------------------------------------------------------------------------ simulate


SIMULATE = [
    "simulate",
    "--duration",
    "3",
    "--beams",
    "601",
    "--capture-format",
    "npz",
    "--set",
    "simulate.tls.stations=2",
    "--set",
    "simulate.tls.angular_step_deg=1.0",
]


def test_simulate_killed_mid_run_leaves_only_staging_and_reruns_cleanly(tmp_path):
    out = tmp_path / "sim"
    hold = ("truth_cloud.ply", tmp_path / "held")  # the capture and truth theta staged
    proc = _start(*SIMULATE, "--out", str(out), hold=hold)
    _held(proc, hold, out, staged="capture.npz")
    assert _kill(proc)[0] == -signal.SIGKILL
    assert (
        _visible(out) == {} and len(_staging(out)) == 1 and _hidden(out) == [_staging(out)[0].name]
    )

    rc, _, stderr = _finish(_start(*SIMULATE, "--out", str(out)))
    assert rc == 0, stderr
    assert _hidden(out) == []
    report = json.loads((out / "simulation.json").read_text())
    assert sorted(_visible(out)) == report["files"]  # the marker lists a complete set


@pytest.mark.slow
def test_simulate_sigterm_keeps_previous_output(tmp_path):
    out = tmp_path / "sim"
    rc, _, stderr = _finish(_start(*SIMULATE, "--out", str(out)))
    assert rc == 0, stderr
    before = _visible(out)
    proc = _start(*SIMULATE, "--seed", "3", "--out", str(out))
    _wait_for(lambda: _staging(out), proc, what="the staging folder")
    rc, _, stderr = _kill(proc, signal.SIGTERM)
    assert rc == 143 and stderr.splitlines() == [ONE_LINE]
    assert _visible(out) == before and _hidden(out) == []


# ------------------------------------------------------------------------------------ in process


def test_publishing_removes_the_old_marker_first_and_writes_the_new_one_last(tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    for name in ("a.csv", "report.json", "z.txt"):
        (out / name).write_text("old\n")
    events: list[str] = []
    real_replace, real_unlink = os.replace, Path.unlink

    def replace(src, dst):
        if not Path(dst).name.startswith("."):  # not the staging folder's owner record
            events.append(f"replace {Path(dst).name}")
            if len(events) == 3:  # die between two renames
                raise KeyboardInterrupt
        real_replace(src, dst)

    def unlink(self, *args, **kwargs):
        events.append(f"unlink {self.name}")
        return real_unlink(self, *args, **kwargs)

    monkeypatch.setattr(atomic.os, "replace", replace)
    monkeypatch.setattr(Path, "unlink", unlink)
    with pytest.raises(KeyboardInterrupt), StagedOutputDir(out) as stage:
        for name in ("a.csv", "report.json", "z.txt"):  # report.json is not written last
            stage.path(name).write_text("new\n")
    assert events == ["unlink report.json", "replace a.csv", "replace z.txt"]
    assert not (out / "report.json").exists()  # a torn publish does not look complete
    assert _hidden(out) == []
    events.clear()
    monkeypatch.setattr(
        atomic.os,
        "replace",
        lambda s, d: (
            Path(d).name.startswith(".") or events.append(f"replace {Path(d).name}"),
            real_replace(s, d),
        ),
    )
    with StagedOutputDir(out) as stage:
        for name in ("a.csv", "report.json", "z.txt"):
            stage.path(name).write_text("new\n")
    assert events == ["unlink report.json", "replace a.csv", "replace z.txt", "replace report.json"]
    assert {p.name: p.read_text() for p in out.iterdir()} == dict.fromkeys(
        ["a.csv", "report.json", "z.txt"], "new\n"
    )


@pytest.mark.parametrize(
    ("names", "marker"),
    [
        (["theta.csv", "report.json", "config.toml"], "report.json"),
        (
            ["capture.npz", "tls_transform.json", "config.toml", "simulation.json"],
            "simulation.json",
        ),
        (["metrics.json", "report.md", "config.toml"], "metrics.json"),
        (["capture.npz", "truth_theta.csv"], "truth_theta.csv"),
    ],
)
def test_the_marker_is_the_sets_report(tmp_path, names, marker):
    with StagedOutputDir(tmp_path) as stage:
        for name in names:
            stage.path(name).write_text("x")
        assert stage.marker_name() == marker


def _age(path: Path, seconds: float) -> None:
    t = time.time() - seconds
    os.utime(path, (t, t))


def _owned(out: Path, **changes) -> Path:
    stage = Path(atomic.tempfile.mkdtemp(prefix=".staging-", dir=out))
    atomic._write_owner(stage)
    owner = read_owner(stage) | changes
    (stage / atomic.OWNER_FILE).write_text(json.dumps(owner))
    return stage


def test_stale_rules(tmp_path):
    out = tmp_path
    week = atomic.STALE_AFTER_S + 60
    dead_pid = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    keep = {
        "live": _owned(out),  # this process
        "other host, recent": _owned(out, host="elsewhere", pid=1),
        "unreadable owner, just created": Path(
            atomic.tempfile.mkdtemp(prefix=".staging-", dir=out)
        ),
    }
    gone = {
        "dead pid": _owned(out, pid=int(dead_pid)),
        "pid reused": _owned(out, process_start=12345),
        "rebooted": _owned(out, boot_id="another-boot"),
        "other host, a week old": _owned(
            out, host="elsewhere", pid=1, created_unix=time.time() - week
        ),
        "no owner, an hour old": Path(atomic.tempfile.mkdtemp(prefix=".staging-", dir=out)),
    }
    if read_owner(keep["live"])["process_start"] is None:
        gone.pop("pid reused")  # no /proc: the start time is not known
    if read_owner(keep["live"])["boot_id"] is None:
        gone.pop("rebooted")
    _age(gone["no owner, an hour old"], atomic.ORPHAN_AFTER_S + 60)
    tag = atomic.machine_tag()
    partial_keep = [
        f".a.{os.getpid()}-{tag}-abcdef.partial.csv",
        ".b.1-00000000-abcdef.partial.laz",
        ".notes",
        "c.partial",
    ]
    partial_gone = [
        f".d.{dead_pid}-{tag}-abcdef.partial.csv",
        ".e.1-00000000-abcdef.partial.ply",
        ".f.0123abcd.partial.csv",
    ]
    for name in partial_keep + partial_gone:
        (out / name).write_text("x")
    _age(out / ".e.1-00000000-abcdef.partial.ply", week)
    _age(out / ".f.0123abcd.partial.csv", atomic.ORPHAN_AFTER_S + 60)

    removed = {p.name for p in remove_stale(out)}
    assert removed == {p.name for p in gone.values()} | set(partial_gone)
    assert all(p.exists() for p in keep.values())
    assert all((out / n).exists() for n in partial_keep)


def test_atomic_path_removes_its_targets_dead_partials(tmp_path):
    _forked(tmp_path, _dead_partial)
    [partial] = tmp_path.glob(".notes.*.partial.csv")
    with atomic_path(tmp_path / "notes.csv") as tmp:
        tmp.write_text("whole\n")
    assert not partial.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["notes.csv"]


def test_guarded_turns_sigterm_into_143_and_restores_the_handler(tmp_path):
    import typer

    from vilma_opt.cli.common import guarded

    app = typer.Typer()
    stage_dirs: list[Path] = []

    @app.command()
    @guarded
    def run(convert: bool = False) -> None:
        with StagedOutputDir(tmp_path / "out") as stage:
            stage_dirs.append(stage.staging_dir)
            stage.path("x.txt").write_text("x")
            try:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(5)  # the handler raises before this ends
            except KeyboardInterrupt:
                if convert:  # an extension that swallows it, as an interrupted import does
                    raise ImportError("initialization failed") from None
                raise

    before = signal.getsignal(signal.SIGTERM)
    for args in ([], ["--convert"]):
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 143, result.output
        assert ONE_LINE in result.output
        assert not stage_dirs[-1].exists() and not (tmp_path / "out").exists()  # it made it
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_signal_while_the_staging_folder_is_created_leaks_nothing(tmp_path, monkeypatch):
    import typer

    from vilma_opt.cli.common import guarded

    real_owner = atomic._write_owner

    def owner_then_sigterm(stage: Path) -> None:
        os.kill(os.getpid(), signal.SIGTERM)  # between mkdtemp and the owner record
        real_owner(stage)

    monkeypatch.setattr(atomic, "_write_owner", owner_then_sigterm)
    app = typer.Typer()

    @app.command()
    @guarded
    def run() -> None:
        with StagedOutputDir(tmp_path / "out") as stage:
            stage.path("x.txt").write_text("x")

    result = CliRunner().invoke(app, [])
    assert result.exit_code == 143 and ONE_LINE in result.output
    assert list((tmp_path / "out").iterdir()) == []
