"""Tests of contactjax.procs: the launcher of `contactjax batch --processes N`.

The launcher is tested with small stand-in children (``python -c``), so no JAX
program compiles here: CPU groups, the children's environment and pinning, the
progress pipe, stopping the others when one dies, and the summary merge. The
whole command against a one-process batch is in ``tests/test_batch.py``.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from contactjax import cli, procs
from contactjax.batch import SUMMARY_FIELDS, write_summary

affinity = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this OS")


def test_core_groups_split_the_cpus_contiguously_and_evenly():
    assert procs.core_groups(2, [0, 1]) == [[0], [1]]
    assert procs.core_groups(2, [0, 1, 2, 3, 4]) == [[0, 1, 2], [3, 4]]
    assert procs.core_groups(3, [4, 5, 6, 7]) == [[4, 5], [6], [7]]
    assert procs.core_groups(1, [0, 1]) == [[0, 1]]
    assert procs.core_groups(3, [0, 1]) is None  # more processes than CPUs: nobody pinned
    with pytest.raises(ValueError, match="n must be >= 1"):
        procs.core_groups(0, [0])


def test_child_argv_drops_processes_and_adds_distributed():
    argv = ["batch", "trials/", "--processes", "2", "--out", "o", "--resume"]
    assert cli._child_argv(argv) == ["batch", "trials/", "--out", "o", "--resume", "--distributed"]
    assert cli._child_argv(["batch", "t", "--processes=4", "--out", "o"]) == ["batch", "t", "--out", "o", "--distributed"]


def test_distributed_settings_read_the_documented_variables(monkeypatch):
    monkeypatch.delenv(procs.ENV_NUM, raising=False)
    monkeypatch.delenv(procs.ENV_ID, raising=False)
    assert procs.distributed_settings() == {}  # left to JAX's cluster detection
    monkeypatch.setenv(procs.ENV_NUM, "4")
    monkeypatch.setenv(procs.ENV_ID, "3")
    assert procs.distributed_settings() == {"num_processes": 4, "process_id": 3}
    monkeypatch.setenv(procs.ENV_ID, "three")
    with pytest.raises(ValueError, match=r"\$JAX_PROCESS_ID='three'"):
        procs.distributed_settings()


# a stand-in child: reports its environment and affinity, sends progress, exits as told
CHILD = textwrap.dedent(
    """
    import json, os, sys, time
    from contactjax.procs import pin_from_env, progress_from_env
    pin_from_env()
    i = int(os.environ["JAX_PROCESS_ID"])
    report = progress_from_env()
    for _ in range(i + 1):
        report(2)
    aff = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    with open(os.path.join(sys.argv[1], f"child-{i}.json"), "w") as fh:
        json.dump({k: os.environ.get(k) for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES",
                   "JAX_PROCESS_ID", "CONTACTJAX_CPUS", "OPENBLAS_NUM_THREADS")} | {"affinity": aff}, fh)
    mode = sys.argv[2]
    if mode == "die" and i == 0:
        os.kill(os.getpid(), 9)
    if mode == "die":
        time.sleep(600)  # stopped by wait() when process 0 dies; a hang guard otherwise
    sys.exit({"ok": 0, "fail": 2 if i == 1 else 0}.get(mode, 0))
    """
)


def _run_children(tmp_path, n, mode, pin=True):
    import json

    got = []
    children, reads = procs.start([sys.executable, "-c", CHILD, str(tmp_path), mode], n, pin=pin)
    codes = procs.wait(children, reads, on_progress=got.append, poll_s=0.05)
    # a child stopped early may not have written its file
    info = [json.loads(f.read_text()) if (f := tmp_path / f"child-{i}.json").is_file() else None for i in range(n)]
    return codes, got, info


def test_children_get_one_coordinator_their_ids_and_report_progress(tmp_path):
    codes, got, info = _run_children(tmp_path, 3, "fail", pin=False)
    assert codes == [0, 2, 0]  # 2 ("some trials failed") does not stop the others
    assert sorted(got) == [2] * 6 and sum(got) == 2 * (1 + 2 + 3)
    assert len({c["JAX_COORDINATOR_ADDRESS"] for c in info}) == 1
    assert info[0]["JAX_COORDINATOR_ADDRESS"].startswith("127.0.0.1:")
    assert [c["JAX_PROCESS_ID"] for c in info] == ["0", "1", "2"]
    assert all(c["JAX_NUM_PROCESSES"] == "3" for c in info)
    assert all(c["CONTACTJAX_CPUS"] is None for c in info)  # pin=False


@affinity
def test_each_child_is_pinned_to_its_own_cpus(tmp_path):
    cpus = procs.available_cpus()
    n = min(2, len(cpus))
    codes, _, info = _run_children(tmp_path, n, "ok")
    assert codes == [0] * n
    groups = procs.core_groups(n)
    for c, g in zip(info, groups):
        assert c["affinity"] == g
        assert c["CONTACTJAX_CPUS"] == ",".join(map(str, g))
        # a BLAS pool no larger than its cores (unless this run set the variable itself)
        assert c["OPENBLAS_NUM_THREADS"] == os.environ.get("OPENBLAS_NUM_THREADS", str(len(g)))
    assert sorted(x for c in info for x in c["affinity"]) == cpus


@affinity
def test_pinning_covers_threads_started_before_it():
    """numpy's import starts OpenBLAS's thread pool before `pin_from_env` runs; those threads
    (here: one started by hand, and numpy's) are pinned too, not only the calling one."""
    cpu = procs.available_cpus()[-1]
    code = textwrap.dedent(
        """
        import os, threading
        import numpy  # noqa: F401  (its BLAS pool, where it starts one)
        ev = threading.Event()
        t = threading.Thread(target=ev.wait)
        t.start()
        from contactjax.procs import pin_from_env
        pin_from_env()
        print(sorted(os.sched_getaffinity(t.native_id)))
        print(sorted({c for tid in os.listdir("/proc/self/task") for c in os.sched_getaffinity(int(tid))}))
        ev.set()
        """
    )
    env = dict(os.environ, CONTACTJAX_CPUS=str(cpu))
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split("\n")[:2] == [f"[{cpu}]", f"[{cpu}]"]


def test_a_killed_child_stops_the_others(tmp_path):
    codes, _, _ = _run_children(tmp_path, 2, "die", pin=False)
    assert codes[0] == -signal.SIGKILL
    assert codes[1] == -signal.SIGTERM  # stopped, not left waiting 600 s


HARNESS = textwrap.dedent(
    """
    import sys
    from contactjax import procs
    child = (
        "import os, signal, sys, time\\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)  # as JAX's multi-process runtime catches it\\n"
        "open(os.path.join(sys.argv[1], 'pid-' + os.environ['JAX_PROCESS_ID']), 'w').write(str(os.getpid()))\\n"
        "time.sleep(600)\\n"
    )
    try:
        procs.run([sys.executable, "-c", child, sys.argv[1]], 2, pin=False)
    except procs.Terminated as e:
        print("stopped:", e)
        sys.exit(143)
    """
)


def _children_of(harness, tmp_path, n=2):
    """The pids a stand-in parent's ``n`` children write to ``tmp_path``, once all have."""
    import time

    deadline = time.monotonic() + 300  # a hang guard, not a speed limit
    while len(list(tmp_path.glob("pid-*"))) < n and time.monotonic() < deadline and harness.poll() is None:
        time.sleep(0.05)
    pids = [int(f.read_text()) for f in sorted(tmp_path.glob("pid-*"))]
    assert len(pids) == n
    return pids


def test_sigterm_to_the_parent_stops_its_children_even_if_they_ignore_it(tmp_path):
    harness = subprocess.Popen([sys.executable, "-c", HARNESS, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        pids = _children_of(harness, tmp_path)
        harness.send_signal(signal.SIGTERM)
        out, _ = harness.communicate(timeout=300)
    finally:
        if harness.poll() is None:
            harness.kill()
    assert harness.returncode == 143 and "stopped: terminated by signal 15" in out
    for pid in pids:  # killed (SIGKILL after the grace period) and reaped
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


CTRL_C_HARNESS = textwrap.dedent(
    """
    import signal, sys
    signal.signal(signal.SIGINT, signal.default_int_handler)  # even if started with SIGINT ignored
    from contactjax import procs
    child = (
        "import os, sys, time\\n"
        "open(os.path.join(sys.argv[1], 'pid-' + os.environ['JAX_PROCESS_ID']), 'w').write(str(os.getpid()))\\n"
        "time.sleep(600)\\n"
    )
    try:
        procs.run([sys.executable, "-c", child, sys.argv[1]], 2, pin=False)
    except KeyboardInterrupt:
        print("interrupted")
        sys.exit(130)
    """
)


def test_ctrl_c_to_the_process_group_ends_the_parent_after_its_children(tmp_path):
    """Ctrl-C in a terminal sends SIGINT to the whole foreground group: the children stop,
    the parent waits for them and raises KeyboardInterrupt, and none is left running. The
    group is a new session whose parent installs Python's SIGINT handler itself, so the
    test does not depend on how pytest was started (a background job ignores SIGINT; its
    children then get the default action back at exec)."""
    harness = subprocess.Popen(
        [sys.executable, "-c", CTRL_C_HARNESS, str(tmp_path)], stdout=subprocess.PIPE, text=True,
        start_new_session=True,
    )
    try:
        pids = _children_of(harness, tmp_path)
        os.killpg(harness.pid, signal.SIGINT)
        out, _ = harness.communicate(timeout=300)
    finally:
        if harness.poll() is None:
            os.killpg(harness.pid, signal.SIGKILL)
    assert harness.returncode == 130 and "interrupted" in out
    for pid in pids:  # stopped and reaped by the parent
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_pin_from_env_ignores_a_bad_setting_with_a_warning():
    code = "from contactjax.procs import pin_from_env; pin_from_env(); print('ran')"
    env = dict(os.environ, CONTACTJAX_CPUS="zero")
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "ran" in proc.stdout
    if hasattr(os, "sched_setaffinity"):
        assert "CONTACTJAX_CPUS='zero'" in proc.stderr and "unpinned" in proc.stderr


def _part(path: Path, names):
    write_summary(path, [{k: "" for k in SUMMARY_FIELDS} | {"name": n, "path": f"t/{n}.npz", "status": "ok"}
                         for n in names])


def test_merge_orders_rows_as_discovered_skips_a_missing_part_and_removes_the_parts(tmp_path):
    paths = [Path(f"t/{n}.npz") for n in ("a", "b", "c", "d", "e")]
    _part(tmp_path / procs.part_summary_name(0), ["a", "c", "e"])  # process 0: every 2nd from the 1st
    _part(tmp_path / procs.part_summary_name(1), ["b", "d"])
    rows = procs.merge_summaries(tmp_path, paths, 3, write_summary)  # process 2 wrote nothing
    assert [r["name"] for r in rows] == ["a", "b", "c", "d", "e"]
    with (tmp_path / "summary.csv").open(newline="") as fh:
        assert [r["name"] for r in csv.DictReader(fh)] == ["a", "b", "c", "d", "e"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.csv"]


@pytest.mark.parametrize("extra, message", [(["--processes", "0"], "must be >= 1"),
                                            (["--processes", "2", "--distributed"], "leave out --distributed")])
def test_bad_processes_settings_exit_2_naming_them(extra, message, tmp_path, capsys):
    rc = cli.main(["batch", str(tmp_path), "--out", str(tmp_path / "o"), *extra])
    assert rc == 2
    assert message in capsys.readouterr().err
