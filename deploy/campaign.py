"""`amsitl campaign`: many in-process scenarios at once, on Ray.

The spec (`deploy.campaign_spec`) gives the runs; each is one Ray task on one CPU
running `deploy.scenario.run_in_process`, the same computation as `amsitl reproduce`
for the same settings. A run never aborts the campaign: its outcome (``ok``,
``diverged``, ``crashed``) comes from the scenario, and any exception in it, or a
worker that dies, is an ``error`` row with the reason.

Every finished row is written at once to ``DIR/rows/<key>.json``, so Ctrl-C (or a
killed driver) keeps every finished run, and a second invocation runs only what is
missing (rows with outcome ``error`` are run again). The tables, the summary and the
plots (`deploy.campaign_report`) are rewritten from the rows at the end.

Without ``address`` a local Ray instance is started quietly (no dashboard, worker
logs not forwarded) with ``workers`` CPUs and shut down at the end; ``auto`` or
``ray://HOST:PORT`` joins a running cluster (README, "Campaigns").
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import TextIO

from deploy.campaign_runs import ROOT, Inputs, code_commit
from deploy.campaign_spec import Campaign, Run, load_spec

EXIT_OK = 0
EXIT_SPEC = 2
EXIT_INTERRUPTED = 130
PACKAGES = ("bridge", "controller", "deploy", "mission", "plant")
START_ATTEMPTS = 3


# ------------------------------------------------------------------ one run (in a worker)


def flat_metrics(m: dict, prefix: str = "") -> dict:
    """`deploy.scenario.metrics` as flat columns (``lowlevel_rms.joints_rad``, ...)."""
    out: dict = {}
    for k, v in m.items():
        if isinstance(v, dict):
            out.update(flat_metrics(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def run_row(run: Run, law: str, scenario, config) -> dict:
    """One run's row: its settings, outcome, every metric, wall time. Never raises.

    The run is exactly ``run_in_process(law, scenario, config=config)``; its
    `deploy.scenario.metrics` are the row's metric columns.
    """
    from deploy.scenario import metrics, run_in_process

    row: dict = {"index": run.index, "key": run.key, **run.settings}
    t0 = time.perf_counter()
    try:
        log = run_in_process(law, scenario, config=config)
        m = metrics(log)
        m.pop("outcome")  # the outcome's own columns below
        m = flat_metrics(m)
        row.update(
            outcome=log.outcome.kind, outcome_t_s=log.outcome.t_s, outcome_reason=log.outcome.reason
        )
        row.update(m)
    except Exception as exc:  # any failure of the run is its row, never the campaign's end
        row.update(outcome="error", outcome_t_s=None, outcome_reason=f"{type(exc).__name__}: {exc}")
    row["wall_s"] = time.perf_counter() - t0
    row["host"] = socket.gethostname()
    row["code_root"] = str(ROOT)
    return row


def error_row(run: Run, reason: str) -> dict:
    """The row of a run whose task failed outside `run_row` (a dead worker, a lost node)."""
    return {
        "index": run.index,
        "key": run.key,
        **run.settings,
        "outcome": "error",
        "outcome_t_s": None,
        "outcome_reason": reason,
    }


def record_run(run: Run, law: str, scenario, config, name: str) -> tuple[bytes, dict]:
    """Rerun with the Rerun recording on: (the ``.rrd`` bytes, the run's flat metrics)."""
    from types import SimpleNamespace

    from bridge.rerun_log import RunRecorder, new_recording_id
    from bridge.robot_description import RobotDescription
    from deploy.scenario import metrics, run_in_process

    log = run_in_process(law, scenario, config=config)
    arrays = log.arrays()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.rrd"
        with RunRecorder(
            sink=f"save={path}",
            recording_id=new_recording_id(),
            desc=RobotDescription.load(),
            recording_name=f"amsitl campaign {name} {run.key}",
        ) as rec:
            rec.log_desired_path(arrays["p_e_d"][::10])
            rec.log_run(SimpleNamespace(**arrays))
        data = path.read_bytes()
    m = metrics(log)
    m.pop("outcome")
    return data, flat_metrics(m)


# ------------------------------------------------------------------ the row store


class RowStore:
    """Finished rows, one JSON file per run key (written atomically)."""

    def __init__(self, out_dir: Path) -> None:
        self.dir = out_dir / "rows"
        self.dir.mkdir(parents=True, exist_ok=True)

    def load(self) -> dict[str, dict]:
        rows = {}
        for p in self.dir.glob("*.json"):
            try:
                rows[p.stem] = json.loads(p.read_text())
            except (OSError, ValueError):
                continue  # a torn file is a run not done
        return rows

    def save(self, row: dict) -> None:
        tmp = self.dir / f".{row['key']}.tmp"
        tmp.write_text(json.dumps(row, indent=1))
        os.replace(tmp, self.dir / f"{row['key']}.json")


# ------------------------------------------------------------------ progress


class Progress:
    """One progress line on ``stream`` (rewritten in place on a terminal): done, outcomes, ETA."""

    def __init__(self, total: int, already: int, stream: TextIO) -> None:
        self.total, self.done, self.stream = total, already, stream
        self.session = 0
        self.counts = {"ok": 0, "diverged": 0, "crashed": 0, "failed": 0}
        self.t0 = time.monotonic()
        self.tty = hasattr(stream, "isatty") and stream.isatty()

    def update(self, row: dict) -> None:
        self.done += 1
        self.session += 1
        kind = row["outcome"]
        kind = "failed" if kind == "error" else kind
        self.counts[kind] = self.counts.get(kind, 0) + 1
        self._show()

    def _show(self) -> None:
        width = 24
        filled = round(width * self.done / max(self.total, 1))
        elapsed = time.monotonic() - self.t0
        left = self.total - self.done
        eta = elapsed / self.session * left if self.session else math.nan
        eta_text = "--" if not math.isfinite(eta) else f"{int(eta // 60)}m{int(eta % 60):02d}s"
        c = self.counts
        line = (
            f"[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total}  "
            f"ok {c['ok']}  diverged {c['diverged']}  crashed {c['crashed']}  failed {c['failed']}"
            f"  ETA {eta_text}"
        )
        self.stream.write(("\r" + line) if self.tty else line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")


# ------------------------------------------------------------------ Ray


def start_ray(workers: int | None, address: str | None) -> float:
    """Start (or join, with ``address``) Ray quietly; returns the seconds it took.

    A local start is tried `START_ATTEMPTS` times: Ray gives its raylet a fixed 30 s to
    register, which a loaded machine can miss. Raises `RayStartError` after that.
    """
    import ray

    t0 = time.perf_counter()
    common = dict(
        include_dashboard=False,
        log_to_driver=False,
        logging_level=logging.ERROR,
        configure_logging=True,
    )
    if address:
        # The driver's own packages go to every worker (Ray uploads them): the cluster
        # needs only the dependencies, and every run flies the driver's code.
        modules = [str(ROOT / p) for p in PACKAGES]
        ray.init(address=address, runtime_env={"py_modules": modules}, **common)
        return time.perf_counter() - t0
    for attempt in range(1, START_ATTEMPTS + 1):
        try:
            # Local workers import this checkout, whatever the driver's working directory.
            ray.init(
                num_cpus=workers or os.cpu_count() or 1,
                runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}},
                **common,
            )
            return time.perf_counter() - t0
        except Exception as exc:  # Ray raises a bare Exception on a start-up timeout
            ray.shutdown()
            if attempt == START_ATTEMPTS:
                raise RayStartError(f"Ray did not start ({attempt} attempts): {exc}") from exc
    raise AssertionError("unreachable")


class RayStartError(RuntimeError):
    """The local Ray instance did not start."""


class Driver:
    """Ray tasks for the runs, at most ``workers`` in flight; rows as they finish."""

    def __init__(self, campaign: Campaign, inputs: Inputs, *, workers: int, local: bool) -> None:
        import ray

        self.ray = ray
        self.campaign, self.inputs = campaign, inputs
        self.workers, self.local = workers, local
        self._run = ray.remote(num_cpus=1, max_retries=0)(run_row)
        self._record = ray.remote(num_cpus=1, max_retries=0)(record_run)
        self.pending: dict = {}

    def run(self, todo: list[Run], on_row) -> None:
        """Run ``todo``; ``on_row(row)`` for each finished one. KeyboardInterrupt cancels the rest."""
        ray, queue = self.ray, list(reversed(todo))
        try:
            while queue or self.pending:
                while queue and len(self.pending) < self.workers:
                    run = queue.pop()
                    ref = self._run.remote(run, *self.inputs.build(run.settings))
                    self.pending[ref] = run
                ready, _ = ray.wait(list(self.pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    run = self.pending.pop(ref)
                    try:
                        row = ray.get(ref)
                    except Exception as exc:  # a dead worker, a lost node: the run's row
                        row = error_row(run, f"{type(exc).__name__}: {str(exc)[-500:]}")
                    if self.local and row.get("code_root", str(ROOT)) != str(ROOT):
                        raise RuntimeError(
                            f"Ray workers run the code in {row['code_root']}, not {ROOT}"
                        )
                    on_row(row)
        except BaseException:
            for ref in self.pending:
                ray.cancel(ref, force=True)
            self.pending.clear()
            raise

    def record(self, runs: list[Run]) -> list[tuple[Run, bytes, dict]]:
        """Rerun ``runs`` with the Rerun recording on, in parallel."""
        name = self.campaign.name
        refs = [
            (run, self._record.remote(run, *self.inputs.build(run.settings), name)) for run in runs
        ]
        return [(run, *self.ray.get(ref)) for run, ref in refs]


# ------------------------------------------------------------------ the command


def run_campaign(
    spec_path: str | Path,
    out_dir: str | Path,
    *,
    workers: int | None = None,
    address: str | None = None,
    record_worst: int = 0,
    stream: TextIO = sys.stderr,
    base=None,
) -> int:
    """Run a campaign into ``out_dir``; 0 when every run has a row, 130 if interrupted.

    ``base``: the `deploy.run_config.RunConfig` every run starts from (None: the
    defaults; ``amsitl campaign --run-config``). Raises `deploy.campaign_spec.SpecError`
    before anything starts for a bad spec.
    """
    from deploy import campaign_report as report

    campaign = load_spec(spec_path, base=base)  # validated: nothing has started yet
    out = Path(out_dir)
    store = RowStore(out)
    (out / "spec.toml").write_text(Path(spec_path).read_text())
    rows = store.load()
    todo = [r for r in campaign.runs if rows.get(r.key, {}).get("outcome", "error") == "error"]
    commit = code_commit()
    kept = {r.key for r in campaign.runs} - {r.key for r in todo}
    stale = {rows[k].get("code_commit") for k in kept} - {commit}
    if stale:
        print(
            f"note: rows kept from other code commits: {', '.join(sorted(map(str, stale)))}",
            file=stream,
        )
    print(
        f"campaign {campaign.name}: {len(campaign.runs)} runs, {len(campaign.runs) - len(todo)} "
        f"already in {out}, {len(todo)} to run",
        file=stream,
    )
    need_ray = bool(todo) or record_worst > 0
    interrupted = False
    driver = None
    owned = False  # a caller's Ray session (tests) is used and left running
    try:
        if need_ray:
            import ray

            owned = not ray.is_initialized()
            if owned:
                startup = start_ray(workers, address)
                print(f"Ray {'joined' if address else 'started'} in {startup:.2f} s", file=stream)
            n = workers or int(ray.cluster_resources().get("CPU", 1))
            driver = Driver(campaign, Inputs(campaign.path.parent), workers=n, local=not address)
        if todo:
            progress = Progress(len(campaign.runs), len(campaign.runs) - len(todo), stream)

            def keep(row: dict) -> None:
                row["code_commit"] = commit
                store.save(row)
                rows[row["key"]] = row
                progress.update(row)

            t0 = time.perf_counter()
            try:
                driver.run(todo, keep)
            except KeyboardInterrupt:
                interrupted = True
            finally:
                progress.close()
            print(
                f"ran {progress.session} runs in {time.perf_counter() - t0:.1f} s "
                f"on {driver.workers} workers",
                file=stream,
            )
        done = [rows[r.key] for r in campaign.runs if r.key in rows]
        files: list[Path] = []
        if todo or not (out / "summary.md").exists():
            files = report.write_all(campaign, done, out)
        if record_worst > 0 and not interrupted:
            files += _record_worst(driver, campaign, done, record_worst, out, stream)
    finally:
        if owned:
            import ray

            ray.shutdown()
    if files:
        print(f"wrote {', '.join(str(f.relative_to(out)) for f in files)} in {out}", file=stream)
    if interrupted:
        print(
            f"interrupted: {len(done)} of {len(campaign.runs)} runs done; run the same command "
            "again to continue",
            file=stream,
        )
        return EXIT_INTERRUPTED
    return EXIT_OK


def _record_worst(driver, campaign, rows, k, out: Path, stream) -> list[Path]:
    from deploy.campaign_report import worst_rows

    by_key = {r.key: r for r in campaign.runs}
    chosen = [by_key[row["key"]] for row in worst_rows(rows, k)]
    worst_dir = out / "worst"
    worst_dir.mkdir(exist_ok=True)
    kept = {row["key"]: row for row in rows}
    paths = []
    for run, data, m in driver.record(chosen):
        path = worst_dir / f"{run.key}.rrd"
        path.write_bytes(data)
        paths.append(path)
        if any(json.dumps(kept[run.key].get(c)) != json.dumps(v) for c, v in m.items()):
            print(f"warning: the recorded rerun of {run.key} differs from its row", file=stream)
    return paths
