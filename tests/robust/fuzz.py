"""A seeded, repeatable fuzz run of vilma-opt's readers.

    python -m tests.robust.fuzz --seed 123 --cases 500 [--format e57 [--format las ...]]
    python -m tests.robust.fuzz --seed 123 --case 17 --format e57     # replay one case
    python -m tests.robust.fuzz --seed 123 --case 17 --format e57 --keep /tmp/case17  # keep it

Case ``k`` of seed ``S`` takes format ``formats[k % len(formats)]`` (all of
:data:`tests.robust.corpus.FORMATS` unless ``--format`` is given) and damages a copy of that
format's valid sample with the mutation drawn from ``numpy.random.default_rng([S, k])``
(truncate, flip bits, splice, zero or fill a block, duplicate a chunk or whole E57 pages,
random garbage). The reader must end in a valid data object (see
:func:`tests.robust.corpus.check_result`) or in an ``InputFileError`` whose message names the
file; anything else (another exception, a crash of a native library, a hang, a message without
the file's name) is a failure, printed with the command that replays it.

Reads run in a worker process, so a segfault in libE57, lazrs or Open3D is reported (and the
worker restarted) instead of killing the run. Exit status: 0 when every case passed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import multiprocessing
import shutil
import sys
import tempfile
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .corpus import FORMATS, Sample, check_result, must_be_exact, mutate_sample, write_sample

CASE_TIMEOUT_S = 60.0
WORKER_MEMORY_BYTES = 8 << 30  # a corrupt size field must fail as an error, not exhaust the machine


# ------------------------------------------------------------------------------- the worker


def _limit_memory() -> None:
    try:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        limit = (
            WORKER_MEMORY_BYTES
            if hard == resource.RLIM_INFINITY
            else min(hard, WORKER_MEMORY_BYTES)
        )
        resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    except (ImportError, ValueError, OSError):
        pass


def _worker(conn, samples: dict[str, Sample]) -> None:
    """Read the files the parent sends; answer (outcome, detail) for each."""
    import warnings

    from vilma_opt.errors import InputFileError
    from vilma_opt.io import guess_kind

    from .corpus import read_format

    warnings.simplefilter("ignore")
    _limit_memory()
    while True:
        try:
            job = conn.recv()
        except EOFError:
            return
        if job is None:
            return
        fmt, path, exact = job
        path = Path(path)
        size = (
            sum(
                p.stat().st_size
                for p in ([path] if path.is_file() else path.parent.rglob("*"))
                if p.is_file()
            )
            if path.exists()
            else 0
        )
        try:
            if fmt in ("e57", "e57-cloud"):
                guess_kind(path)  # as `vilma-opt info` and `convert` do first
            value = read_format(fmt, path)
        except InputFileError as exc:
            text = str(exc)
            if str(path) not in text:
                answer = ("bug", f"InputFileError does not name the file: {text}")
            elif "\n" in text.strip():
                answer = ("bug", f"InputFileError message spans several lines: {text!r}")
            else:
                answer = ("input-error", text)
        except BaseException as exc:  # noqa: BLE001 - every other outcome is the finding
            answer = ("bug", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}")
        else:
            problem = check_result(samples[fmt], value, size, exact)
            answer = ("bug", f"read succeeded but {problem}") if problem else ("ok", "")
        conn.send(answer)


class _Worker:
    def __init__(self, samples: dict[str, Sample]):
        self.samples = samples
        self.proc = None
        self.conn = None
        self.restarts = -1

    def _start(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker, args=(child, self.samples), daemon=True)
        self.proc.start()
        child.close()
        self.conn = parent
        self.restarts += 1

    def read(self, fmt: str, path: Path, exact: bool, timeout_s: float) -> tuple[str, str]:
        if self.proc is None or not self.proc.is_alive():
            self._start()
        self.conn.send((fmt, str(path), exact))
        if not self.conn.poll(timeout_s):
            self._kill()
            return "hang", f"no answer within {timeout_s:.0f} s"
        try:
            return self.conn.recv()
        except (EOFError, ConnectionError):
            self.proc.join(5)
            code = self.proc.exitcode
            self._kill()
            how = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
            return "crash", f"the reading process died ({how})"

    def _kill(self) -> None:
        if self.proc is not None:
            if self.proc.is_alive():
                self.proc.kill()
            self.proc.join(5)
        if self.conn is not None:
            self.conn.close()
        self.proc = self.conn = None

    def close(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            try:
                self.conn.send(None)
                self.proc.join(5)
            except (OSError, EOFError):
                pass
        self._kill()


# ------------------------------------------------------------------------------- the run


@dataclass
class Failure:
    seed: int
    case: int
    fmt: str
    mutation: str
    outcome: str
    detail: str
    formats: tuple[str, ...]

    def replay(self) -> str:
        fmts = "".join(f" --format {f}" for f in self.formats) if self.formats != FORMATS else ""
        return f"python -m tests.robust.fuzz --seed {self.seed} --case {self.case}{fmts}"

    def __str__(self) -> str:
        first = self.detail.strip().splitlines()[0] if self.detail.strip() else ""
        return (
            f"FAIL seed={self.seed} case={self.case} format={self.fmt} [{self.mutation}] "
            f"-> {self.outcome}: {first}\n  replay: {self.replay()}"
        )


@dataclass
class FuzzReport:
    seed: int
    cases: list[int]
    outcomes: Counter = field(default_factory=Counter)
    by_format: dict[str, Counter] = field(default_factory=dict)
    failures: list[Failure] = field(default_factory=list)
    seconds: float = 0.0
    worker_restarts: int = 0

    @property
    def rate(self) -> float:
        return len(self.cases) / self.seconds if self.seconds > 0 else float("nan")

    def summary(self) -> str:
        lines = [
            f"seed {self.seed}: {len(self.cases)} cases in {self.seconds:.1f} s "
            f"({self.rate:.1f} cases/s), worker restarts {self.worker_restarts}"
        ]
        for fmt, counts in sorted(self.by_format.items()):
            lines.append(f"  {fmt:10s} " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
        lines.append(
            "  total      " + ", ".join(f"{k} {v}" for k, v in sorted(self.outcomes.items()))
        )
        return "\n".join(lines)


def case_format(case: int, formats: tuple[str, ...]) -> str:
    return formats[case % len(formats)]


def build_samples(
    folder: Path, formats: tuple[str, ...]
) -> tuple[dict[str, Sample], dict[str, bytes]]:
    """The valid sample of each format, and a second valid file's bytes to splice from."""
    samples, donors = {}, {}
    for fmt in formats:
        samples[fmt] = write_sample(fmt, folder / "valid" / fmt)
        donor = write_sample(fmt, folder / "donor" / fmt, seed=1)
        donors[fmt] = (folder / "donor" / fmt / donor.mutable[0]).read_bytes()
    return samples, donors


def run_fuzz(
    seed: int,
    cases: int | list[int],
    formats: tuple[str, ...] = FORMATS,
    *,
    keep: Path | None = None,
    timeout_s: float = CASE_TIMEOUT_S,
    log=None,
) -> FuzzReport:
    """Run the cases (``range(cases)`` or the listed case numbers); see the module docstring."""
    formats = tuple(formats)
    unknown = set(formats) - set(FORMATS)
    if unknown:
        raise ValueError(f"unknown formats {sorted(unknown)}; choose from {', '.join(FORMATS)}")
    numbers = list(range(cases)) if isinstance(cases, int) else list(cases)
    report = FuzzReport(seed, numbers)
    with tempfile.TemporaryDirectory(prefix="vilma-fuzz-") as tmp:
        work = Path(tmp)
        samples, donors = build_samples(work, formats)
        worker = _Worker(samples)
        start = time.perf_counter()
        try:
            for k in numbers:
                fmt = case_format(k, formats)
                rng = np.random.default_rng([seed, k])
                case_dir = work / f"case{k}"
                path, mutation = mutate_sample(samples[fmt], case_dir, rng, donors[fmt])
                exact = must_be_exact(samples[fmt], mutation)
                outcome, detail = worker.read(fmt, path, exact, timeout_s)
                report.outcomes[outcome] += 1
                report.by_format.setdefault(fmt, Counter())[outcome] += 1
                failed = outcome not in ("ok", "input-error")
                if failed:
                    failure = Failure(seed, k, fmt, mutation, outcome, detail, formats)
                    report.failures.append(failure)
                    if log:
                        log(str(failure))
                elif log and len(numbers) == 1:
                    log(f"case {k} format={fmt} [{mutation}] -> {outcome}: {detail}")
                if keep is not None and (failed or len(numbers) == 1):
                    dest = keep / f"seed{seed}-case{k}"
                    shutil.rmtree(dest, ignore_errors=True)
                    shutil.copytree(case_dir, dest)
                    if log:
                        log(f"  kept in {dest}")
                shutil.rmtree(case_dir, ignore_errors=True)
        finally:
            report.seconds = time.perf_counter() - start
            report.worker_restarts = max(worker.restarts, 0)
            worker.close()
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tests.robust.fuzz", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the run (default 0)")
    parser.add_argument("--cases", type=int, default=100, help="number of cases (default 100)")
    parser.add_argument("--case", type=int, action="append", help="run only this case (repeatable)")
    parser.add_argument(
        "--format", action="append", choices=FORMATS, help="formats (repeatable; default all)"
    )
    parser.add_argument(
        "--keep", type=Path, help="copy failing (or the replayed) cases' files here"
    )
    parser.add_argument("--timeout", type=float, default=CASE_TIMEOUT_S, help="seconds per case")
    args = parser.parse_args(argv)
    formats = tuple(args.format) if args.format else FORMATS
    cases = args.case if args.case else args.cases
    report = run_fuzz(
        args.seed,
        cases,
        formats,
        keep=args.keep,
        timeout_s=args.timeout,
        log=lambda s: print(s, flush=True),
    )
    print(report.summary())
    return 1 if report.failures else 0


if __name__ == "__main__":
    sys.exit(main())
