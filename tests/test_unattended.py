"""Unattended operation: sd_notify and the watchdog, injected faults, hostile query selectors."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ringlocd.drivers.sim.params import SimParams
from ringlocd.drivers.sim.scene import build_scene
from ringlocd.modes import MODES
from ringlocd.service.queries import (
    QUOTE_MAX,
    QueryRefused,
    mode_request,
    no_parameters,
    parameters,
    quote,
)

from .daemon_util import DaemonProcess, client, endpoint, free_port, get_json
from .test_daemon import _poses
from .test_schemas import validate

pytestmark = pytest.mark.slow


def test_systemd_sees_ready_then_watchdog_then_silence_when_the_loop_stalls(tmp_path: Path) -> None:
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.2)
    port = free_port()
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"}
    # Real time, 0.65 s per acquisition (gray, depth, gray); the 10th capture hangs.
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ringlocd",
            "run",
            "--listen",
            endpoint(port),
            "--mode",
            "dynamic_fast",
            "--source",
            "sim://?rings=1&stall_after=9",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    got: list[tuple[float, str]] = []
    quiet_s = 5.0  # two watchdog periods and a margin: long enough for systemd to act
    try:
        t0 = time.monotonic()
        # Listen until the pings have stopped for quiet_s, however long the daemon took to start
        # (its imports take 2-4 s on a busy 2-core machine, which moves the stall), or give up.
        while (now := time.monotonic() - t0) < 40:
            pings = [t for t, m in got if m == "WATCHDOG=1"]
            if pings and now - pings[-1] > quiet_s:
                break
            with contextlib.suppress(TimeoutError):  # nothing this 0.2 s
                got.append((time.monotonic() - t0, sock.recv(4096).decode()))
        end = time.monotonic() - t0
        with client(port) as s:
            health, _ = get_json(s, "ringloc/cam0/health")
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
        sock.close()
    assert proc.returncode == 0, err
    ready = [t for t, m in got if "READY=1" in m]
    dogs = [t for t, m in got if m == "WATCHDOG=1"]
    assert ready and ready[0] < min(dogs)
    assert any("STATUS=" in m for _, m in got)
    assert len(dogs) >= 3
    gaps = np.diff(dogs)
    # Sent every half period (1 s) while the loops run; the claim systemd acts on is one ping
    # within every period (2 s), which a busy 2-core machine must still meet.
    assert np.all(gaps < 2.0), gaps
    assert end - dogs[-1] > quiet_s  # then nothing: the stalled loop gets the service restarted
    assert health is not None and health["state"] == "degraded"
    assert "acquire loop stalled" in health["reason"]
    assert "watchdog withheld" in err


def _health_until(d: DaemonProcess, pred: object, timeout: float = 40.0) -> list[dict[str, object]]:
    seen = []
    deadline = time.monotonic() + timeout
    with client(d.port) as s:
        while time.monotonic() < deadline:
            h, _ = get_json(s, "ringloc/cam0/health", timeout=1.0)
            if h is not None:
                validate("health", h)  # in every state a test drives the daemon into
                seen.append(h)
                if pred(h):  # type: ignore[operator]
                    return seen
            time.sleep(0.1)
    raise AssertionError(f"condition not reached; last health {seen[-1] if seen else None}")


def test_corrupt_frames_are_counted_and_never_become_poses() -> None:
    url = "sim://?seed=51&rings=2&tilt_deg=10&clock=virtual&corrupt_every=2"
    d = DaemonProcess(url)
    try:
        d.wait_ready()
        seen = _health_until(d, lambda h: h["faults"].get("bad frame", 0) >= 6)
        assert any(h["state"] == "degraded" for h in seen)
        last = seen[-1]
        reasons = last["last_error"]["message"]  # type: ignore[index]
        assert "bad frame" in reasons
        from .test_daemon import _poses

        truth = build_scene(SimParams(seed=51, rings=2, tilt_deg=10)).truth()
        msgs = _poses(d.port, "ringloc/cam0/poses", 8)
        for msg in msgs:
            # Every published message is a sound frame: both rings, each where it is. A corrupt
            # frame that got through would show here (no depth: no markers; wrong size: none).
            assert len(msg["markers"]) == 2, msg["rejected"]  # type: ignore[arg-type]
            for m in msg["markers"]:  # type: ignore[attr-defined]
                err = min(
                    np.linalg.norm(np.subtract(m["entry_point_mm"], t.entry_point_mm))
                    for t in truth.markers
                )
                assert err < 0.5
        seqs = [msg["seq"] for msg in msgs]
        assert seqs == sorted(set(seqs))  # each frame once, in order
        health = _health_until(d, lambda h: True)[-1]
        frames = health["frames"]
        # Corrupt acquisitions are refused at the camera contract and never reach the pipeline:
        # every frame processed was captured whole, and the bad ones are counted apart.
        assert frames["processed"] <= frames["captured"]  # type: ignore[index]
        assert health["faults"]["bad frame"] >= 6  # type: ignore[index]
        code, _, err = d.terminate()
        assert code == 0, err[-3000:]
    finally:
        if d.proc.poll() is None:
            d.proc.kill()


def test_a_disconnect_goes_offline_and_recovers_without_a_restart() -> None:
    url = "sim://?seed=52&rings=1&disconnect_after=6&disconnect_for_s=1.5"
    d = DaemonProcess(url, extra=("--mode", "dynamic_fast"))
    try:
        d.wait_ready()
        offline = _health_until(d, lambda h: h["state"] == "camera_offline")[-1]
        assert "disconnect" in str(offline["reason"])
        before = offline["frames"]["processed"]  # type: ignore[index]
        # Wait for the recovered state itself: the frame counter rises a moment before the
        # processing thread sets the state, so reading both at once races on a busy machine.
        back = _health_until(
            d,
            lambda h: (
                h["camera"]["online"]
                and h["frames"]["processed"] > before
                and h["state"] in ("ok", "degraded")
            ),
        )[-1]  # type: ignore[index]
        assert back["faults"]["camera lost"] >= 1  # type: ignore[index]
        assert d.proc.poll() is None  # the same process: no restart
        code, _, _ = d.terminate()
        assert code == 0
    finally:
        if d.proc.poll() is None:
            d.proc.kill()


params = st.dictionaries(st.text(max_size=12), st.text(max_size=20), max_size=4)


@given(params)
def test_mode_selector_answers_or_refuses_never_raises(p: dict[str, str]) -> None:
    try:
        wanted = mode_request(p)
    except QueryRefused as why:
        assert str(why)
        assert p  # an empty selector is always fine
    else:
        assert wanted is None or wanted in MODES
        assert set(p) <= {"set"}


pairs = st.lists(
    st.tuples(st.sampled_from(["set", "x", "set "]) | st.text(max_size=12), st.text(max_size=300)),
    max_size=4,
)


@given(pairs)
def test_a_repeated_parameter_is_refused_by_name_and_no_refusal_echoes_a_payload(
    p: list[tuple[str, str]],
) -> None:
    keys = [k for k, _ in p]
    try:
        got = parameters(p)
        wanted = mode_request(got)
    except QueryRefused as why:
        text = str(why)
        seen: set[str] = set()
        repeated = [k for k in keys if k in seen or seen.add(k)]  # in the order they repeat
        if repeated:
            assert "more than once" in text and quote(repeated[0])[:40] in text
        # The refusal names the problem; it never carries more than QUOTE_MAX of any value.
        assert len(text) <= 3 * (QUOTE_MAX + 30) + 120
        for _, v in p:
            if len(v) > QUOTE_MAX:
                assert v not in text
    else:
        assert len(set(keys)) == len(keys) and set(got) <= {"set"}
        assert wanted is None or wanted in MODES


def test_refusals_quote_at_most_80_characters() -> None:
    with pytest.raises(QueryRefused) as why:
        mode_request({"set": "x" * 100_000})
    assert "x" * 81 not in str(why.value) and "100000 characters" in str(why.value)
    with pytest.raises(QueryRefused, match="'set' is given more than once"):
        parameters([("set", "oneshot"), ("set", "static_fast")])


@given(params)
def test_health_and_latency_selectors_refuse_any_parameter(p: dict[str, str]) -> None:
    for key in ("ringloc/cam0/health", "ringloc/cam0/latency"):
        if p:
            with pytest.raises(QueryRefused, match="takes no parameters"):
                no_parameters(key, p)
        else:
            no_parameters(key, p)


selector_text = st.text(
    alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00#"), max_size=30
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(leaf=st.sampled_from(["health", "latency", "mode"]), tail=selector_text)
def test_a_live_daemon_answers_every_selector(live: DaemonProcess, leaf: str, tail: str) -> None:
    with client(live.port) as s:
        ok, err = get_json(s, f"ringloc/cam0/{leaf}?{tail}", timeout=3.0)
        assert ok is not None or err is not None  # an answer, never silence
        alive, _ = get_json(s, "ringloc/cam0/health", timeout=3.0)
        assert alive is not None


def test_a_live_daemon_refuses_a_repeated_parameter_and_a_huge_value(live: DaemonProcess) -> None:
    with client(live.port) as s:
        ok, err = get_json(s, "ringloc/cam0/mode?set=oneshot;set=static_fast")
        assert ok is None and err is not None and "'set' is given more than once" in err
        ok, err = get_json(s, "ringloc/cam0/mode?set=" + "y" * 20_000)
        assert ok is None and err is not None and len(err) < 300 and "20000 characters" in err
        ok, _ = get_json(s, "ringloc/cam0/mode")
        assert ok is not None and ok["mode"] == "static_balance"  # neither changed anything


@pytest.fixture(scope="module")
def live() -> object:
    d = DaemonProcess("sim://?seed=53&rings=1&clock=virtual")
    d.wait_ready()
    yield d
    d.terminate()


def test_a_pipeline_exception_is_counted_not_fatal_and_degraded_returns_to_ok() -> None:
    d = DaemonProcess("", module="tests.faulty_pipeline_daemon")
    try:
        d.wait_ready(processed=False)
        hurt = _health_until(d, lambda h: h["faults"].get("pipeline failure", 0) >= 3)[-1]
        assert hurt["state"] == "degraded" and "injected pipeline bug" in str(hurt["reason"])
        healed = _health_until(
            d, lambda h: h["state"] == "ok" and h["frames"]["processed"] > 2, timeout=60
        )[-1]
        assert healed["faults"]["pipeline failure"] == 3  # counted once each, and no more
        assert d.proc.poll() is None
        code, _, err = d.terminate()
        assert code == 0, err[-2000:]
        assert "pipeline failed on frame" in err  # logged with its traceback
    finally:
        if d.proc.poll() is None:
            d.proc.kill()


def _children(task: Path) -> list[str]:
    with contextlib.suppress(FileNotFoundError):  # a thread that just ended
        return (task / "children").read_text().split()
    return []


def _ring_workers(pid: int) -> list[int]:
    """The daemon's ring worker processes: its children that multiprocessing spawned (not its
    resource tracker), from whichever of its threads started them."""
    children = [c for t in Path(f"/proc/{pid}/task").iterdir() for c in _children(t)]
    workers = []
    for c in children:
        with contextlib.suppress(FileNotFoundError):
            cmd = Path(f"/proc/{c}/cmdline").read_bytes().replace(b"\0", b" ")
            if b"spawn_main" in cmd:
                workers.append(int(c))
    return workers


def test_a_ring_worker_that_dies_costs_a_frame_not_the_daemon(tmp_path: Path) -> None:
    """With the rings on worker processes, a crash in a native library while refining one kills
    a worker, not the daemon: the frame is counted as a fault, fresh workers start after the
    back-off, and the next frames are located as before."""
    cfg = tmp_path / "ringlocd.toml"
    cfg.write_text("[pipeline]\nprocesses = 2\n\n[recovery]\nbackoff_initial_s = 0.2\n")
    d = DaemonProcess("sim://?seed=4&rings=2&clock=virtual", extra=("--config", str(cfg)))
    try:
        d.wait_ready()
        workers = _ring_workers(d.proc.pid)
        assert len(workers) == 2
        os.kill(workers[0], 9)
        hurt = _health_until(d, lambda h: h["faults"].get("ring worker died", 0) >= 1)[-1]
        after = hurt["frames"]["processed"]
        healed = _health_until(
            d, lambda h: h["frames"]["processed"] > after + 2 and h["state"] == "ok", timeout=60
        )[-1]
        assert healed["faults"]["ring worker died"] == 1
        fresh = _ring_workers(d.proc.pid)
        assert len(fresh) == 2 and workers[0] not in fresh
        (msg,) = _poses(d.port, "ringloc/cam0/poses", 1)
        assert len(msg["markers"]) == 2  # type: ignore[arg-type]
        code, _, err = d.terminate()
        assert code == 0, err[-2000:]
        assert "a ring worker died on frame" in err
        assert not [w for w in fresh if Path(f"/proc/{w}").exists()]  # stopped with the daemon
    finally:
        if d.proc.poll() is None:
            d.proc.kill()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "systemd-stop"])
def test_a_stop_while_the_ring_workers_start_ends_the_daemon_cleanly(
    tmp_path: Path, sig: signal.Signals
) -> None:
    """Ctrl-C reaches the terminal's whole process group and systemd's stop every process of the
    unit, so workers still importing the pipeline get it too. The daemon still exits 0, with no
    traceback from it or its workers, and leaves no worker behind."""
    cfg = tmp_path / "ringlocd.toml"
    cfg.write_text("[pipeline]\nprocesses = 2\n")
    d = DaemonProcess("sim://?seed=4&rings=2&clock=virtual", extra=("--config", str(cfg)))
    try:
        deadline = time.monotonic() + 60
        workers: list[int] = []
        while len(workers) < 2 and time.monotonic() < deadline and d.proc.poll() is None:
            workers = _ring_workers(d.proc.pid)
            time.sleep(0.01)
        assert len(workers) == 2, "the workers did not appear"
        for pid in [d.proc.pid, *workers]:  # as the process group or the unit's cgroup gets it
            os.kill(pid, sig)
        _, err = d.proc.communicate(timeout=30)
        assert d.proc.returncode == 0, err[-2000:]
        assert "did not start" not in err  # a stop, not a fault
        assert "Traceback" not in err, err[-2000:]
        assert not [w for w in workers if Path(f"/proc/{w}").exists()]
    finally:
        if d.proc.poll() is None:
            d.proc.kill()


def test_ring_workers_that_cannot_start_leave_the_rings_on_the_threads() -> None:
    """A broken install, TasksMax or memory can keep the workers from starting: the daemon
    counts it as a fault, says so in its log, and locates the rings on its threads."""
    d = DaemonProcess("", module="tests.faulty_pipeline_daemon", extra=("--workers-fail",))
    try:
        d.wait_ready(timeout=90)
        h = _health_until(d, lambda h: h["frames"]["processed"] >= 2 and h["state"] == "ok")[-1]
        assert h["faults"] == {"ring workers did not start": 1}
        (msg,) = _poses(d.port, "ringloc/cam0/poses", 1)
        assert len(msg["markers"]) == 2  # type: ignore[arg-type]
        assert not _ring_workers(d.proc.pid)
        code, _, err = d.terminate()
        assert code == 0, err[-2000:]
        assert "injected: 2 ring workers cannot start" in err
        assert "the rings run on the threads" in err
    finally:
        if d.proc.poll() is None:
            d.proc.kill()


def test_a_real_time_source_faster_than_processing_drops_frames_and_counts_them() -> None:
    d = DaemonProcess("", module="tests.faulty_pipeline_daemon", extra=("--slow",))
    try:
        d.wait_ready(processed=False, timeout=90)
        h = _health_until(
            d, lambda h: h["frames"]["dropped"] >= 1 and h["frames"]["processed"] >= 1, timeout=60
        )[-1]
        frames = h["frames"]
        # Latest wins: an unprocessed pair is replaced, never queued; each replaced one counts.
        assert frames["captured"] >= frames["processed"] + frames["dropped"]
        code, _, err = d.terminate()
        assert code == 0, err[-2000:]
    finally:
        if d.proc.poll() is None:
            d.proc.kill()
