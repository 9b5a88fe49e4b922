"""Reliability benchmark: hostile input on every link, floods, a lossy sim link, lockstep under load.

What it measures (``morph-gcs bench reliability``, also part of ``bench all``):

- **hostile datagrams**: ``datagrams`` per link (GCS udpin, the socket of a GCS
  udpout link, the plant's sim link, the autopilot's sim link) from
  :mod:`gcs_tools.bench.hostile`, at least 1 000 valid-CRC frames of each
  handled type among them; then: is every process alive, are parameters and
  mission unchanged, is the vehicle still armed and flying;
- **floods** in a real-time flight (plant at x1) of a short mission: one datagram
  packed with 4 642 PARAM_REQUEST_LIST frames three times 3 s apart, and a
  full-speed stream of hostile datagrams; the largest wall-clock gap between
  two control steps, the largest altitude difference to the same flight
  unattacked, and whether the mission completed;
- **lossy lockstep**: the paper scenario through a sim link with 20 % loss,
  5 % duplication and 5 % reordering each way, against the clean link: speed
  ratio and whether the truth logs are bit-identical;
- **determinism**: the same lockstep flight on an idle machine and beside two
  CPU-burning processes: bit-identical truth logs and equal fallback counts;
- **bad bundles**: every kind of :mod:`.bundle_corpus` as ``--model`` at start and over
  zenoh to a vehicle on the ground (:mod:`.model_acceptance`): accepted 0, each refused
  with its reason, and a good bundle accepted both ways;
- **acknowledged means durable**: ``kills`` times, the autopilot is killed with SIGKILL
  right after an acknowledgement, in turn during a burst of PARAM_SETs (after a random
  one of its echoes) and right after the MISSION_ACK of an upload; after each kill the
  state directory must hold every acknowledged value (or one set after it) and whole
  files. Goal: 0 acknowledged values lost;
- **a vehicle gone is said**: ``morph-gcs watch`` and ``fly`` each run against a vehicle
  whose autopilot is then killed; the wall time from the kill to their one-line report and
  exit (code 1). Goal: within 3 s.
"""

from __future__ import annotations

import json
import os
import platform
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Required, TypedDict

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from autopilot.params import CONTROLLERS
from morph_core.mission_item import MissionItem
from sitl_plant.recorder import load_truth_log

from ..client.gcs_client import GcsClient
from ..sitl.launch import AutopilotProcess, PlantProcess
from . import model_acceptance
from .hostile import GCS_TYPES, HostileGcs, HostilePlant
from .impair import ImpairedLink, Impairment
from .paper import NO_CLIPPING, TARGET, noise_file

TRIMMED = ("--airspeed", "40", "--alpha", "0.1257", "--theta", "0.1257", "--altitude", "5000")
LOSSY = Impairment(loss=0.2, duplicate=0.05, reorder=0.05, seed=1)
GOAL_GAP_MS = 20.0
GOAL_ALT_M = 0.5
GOAL_LOSSY_SPEED = 0.3


def identical_logs(a: dict, b: dict) -> bool:
    """Two truth logs equal bit for bit (NaN where the other has NaN)."""
    return a.keys() == b.keys() and all(
        a[k].shape == b[k].shape and np.array_equal(a[k], b[k], equal_nan=True) for k in a
    )


def cpu_hogs(n: int) -> list[subprocess.Popen]:
    """``n`` processes that burn a core each, until killed."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def _stop(procs) -> None:
    for p in procs:
        p.kill()
        p.wait()


def lockstep_flight(
    workdir: Path,
    *,
    controller: str = "csdre_manifold",
    seconds: float = 20.0,
    seed: int = 0,
    noise: str = "none",
    impairment: Impairment | None = None,
    hogs: int = 0,
    spin_us: int | None = None,
) -> dict:
    """The paper scenario (GUIDED to 40 m/s, 5000 m) in lockstep; truth columns, wall time, autopilot stats
    (``spin_us``: both processes' ``--spin-us``, their default when None)."""
    workdir.mkdir(parents=True, exist_ok=True)
    truth, stats = workdir / "truth.csv", workdir / "autopilot.json"
    plant_args = ["--seed", str(seed), "--log", str(truth), "--max-steps", str(int(round(seconds / 0.01)))]
    plant_args += ["--stats-json", str(workdir / "plant.json")]
    spin = [] if spin_us is None else ["--spin-us", str(spin_us)]
    plant_args += spin
    if noise_file(noise):
        plant_args += ["--config", str(noise_file(noise))]
    burners = cpu_hogs(hogs)
    proxy = None
    try:
        with PlantProcess(*plant_args) as plant, GcsClient("udpin:127.0.0.1:0") as g:
            proxy = ImpairedLink(plant.port, impairment) if impairment else None
            sim_port = proxy.port if proxy else plant.port
            args = [
                "--no-default-gcs",
                "--gcs",
                f"udpout:127.0.0.1:{g.local_port}",
                "--no-zenoh",
                "--stats-json",
                str(stats),
                "--param",
                f"CTRL_TYPE={CONTROLLERS.index(controller)}",
                *spin,
            ]
            for p in NO_CLIPPING:
                args += ["--param", p]
            with AutopilotProcess(sim_port, workdir / "state", *args) as ap:
                g.wait_ready(20.0)
                g.set_mode("GUIDED")
                g.command(M.MAV_CMD_DO_CHANGE_SPEED, 0, TARGET.airspeed_m_s)
                g.command(M.MAV_CMD_DO_CHANGE_ALTITUDE, TARGET.alt_m)
                t0 = time.monotonic()
                g.arm()
                while plant.alive():  # it exits after --max-steps
                    g.recv(None, 0.05)
                wall = time.monotonic() - t0
                ap.stop()
    finally:
        _stop(burners)
        if proxy is not None:
            proxy.close()
    doc = json.loads(stats.read_text())
    plant_stats = workdir / "plant.json"
    return {
        "columns": load_truth_log(truth),
        "wall_s": wall,
        "stats": doc,
        "plant_stats": json.loads(plant_stats.read_text()) if plant_stats.exists() else None,
        "seconds": seconds,
        "impairment": proxy.counts.as_dict() if proxy else None,
    }


# --- hostile datagrams per link ---------------------------------------------------------------
def _small_mission() -> list[MissionItem]:
    return [
        MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=5000.0),
        MissionItem(1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, z=20.0),
        MissionItem(2, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=600.0),
    ]


def _send_all(send, make, n: int, pace_every: int = 64) -> dict:
    kinds: dict[str, int] = {}
    for i in range(n):
        data, kind = make()
        kinds[kind] = kinds.get(kind, 0) + 1
        send(data)
        if i % pace_every == 0:
            time.sleep(0.0005)  # hostile, not a flood: the receive buffers are not under test here
    return kinds


def hostile_gcs(workdir: Path, datagrams: int) -> dict:
    """``datagrams`` at the udpin link and as many at the udpout link's socket (from the GCS's address)."""
    out = {}
    with (
        PlantProcess(*TRIMMED) as plant,
        GcsClient("udpin:127.0.0.1:0") as g,
        AutopilotProcess(
            plant.port,
            workdir / "state",
            "--no-default-gcs",
            "--no-zenoh",
            "--gcs",
            f"udpout:127.0.0.1:{g.local_port}",
            "--gcs",
            "udpin:127.0.0.1:0",
        ) as ap,
    ):
        g.wait_ready(10.0)
        g.mission_upload(_small_mission())
        g.set_mode("GUIDED")
        g.arm()
        before = {n: pv.value for n, pv in g.param_list().items()}
        hostile = HostileGcs(seed=21)
        t0 = time.monotonic()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            udpin = ("127.0.0.1", ap.listening_port())
            out["udpin"] = _send_all(lambda d: raw.sendto(d, udpin), hostile.datagram, datagrams)
        (vehicle_addr,) = g.conn.clients
        out["udpout"] = _send_all(lambda d: g.conn.port.sendto(d, vehicle_addr), hostile.datagram, datagrams)
        wall = time.monotonic() - t0
        time.sleep(2.0)
        after = {n: pv.value for n, pv in g.param_list().items()}
        hud = g.recv("VFR_HUD", 5.0)
        hb = g.recv("HEARTBEAT", 5.0)
        result = {
            "per_link": {
                link: {
                    "datagrams": sum(k.values()),
                    "valid_frames_min_per_type": min(k.get(t, 0) for t in GCS_TYPES),
                }
                for link, k in out.items()
            },
            "wall_s": wall,
            "autopilot_alive": ap.alive(),
            "plant_alive": plant.alive(),
            "params_unchanged": after == before,
            "mission_unchanged": g.mission_download() == _small_mission(),
            "armed_and_flying": bool(hb and hb.base_mode & 128 and hud and abs(hud.alt - 5000.0) < 10.0),
        }
    return result


def hostile_plant_side(datagrams: int) -> dict:
    """Commands with hostile channels and times, and junk, from the pinned peer and from a stranger."""
    from morph_core.simlink import ActuatorCommand

    from ..sitl.simclient import SimClient

    hostile = HostilePlant(seed=22)
    with (
        PlantProcess() as plant,
        SimClient.from_endpoint(plant.endpoint) as c,
        SimClient.from_endpoint(plant.endpoint) as stranger,
    ):
        s = c.hello()
        c.step(ActuatorCommand(-0.289, 42.62, 0.2))
        n = 0
        while n < datagrams:
            c.send(hostile.command(c.mav, s.time_us))
            c.send(hostile.junk())
            stranger.send(hostile.command(stranger.mav, s.time_us))
            n += 3
            if n % 192 == 0:
                time.sleep(0.0005)
        time.sleep(0.2)
        alive = plant.alive()
    return {"datagrams": n, "plant_alive": alive}


def hostile_autopilot_sim_side(workdir: Path, datagrams: int) -> dict:
    """A fake plant answers every command with hostile steps, replays and junk."""
    from morph_core.simlink import (
        PLANT_COMPONENT_ID,
        PLANT_SYSTEM_ID,
        ActuatorCommand,
        PlantIdentity,
        SimState,
        encode_identity,
        encode_state,
        new_mavlink,
    )

    hostile = HostilePlant(seed=23)
    mav = new_mavlink(PLANT_SYSTEM_ID, PLANT_COMPONENT_ID)
    ident = PlantIdentity(5, True)

    def good(t_us: int) -> bytes:
        s = SimState(
            t_us,
            40.0,
            0.1257,
            0.1257,
            0.0,
            5000.0,
            0.0,
            47.4,
            8.5,
            (40.0, 0.0, 0.0),
            (0.0, 0.0, -9.8),
            35.0,
            ActuatorCommand(-0.289, 42.62, 0.2),
        )
        return b"".join(encode_state(mav, s, encode_identity(mav, ident)))

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as fake, GcsClient("udpin:127.0.0.1:0") as g:
        fake.bind(("127.0.0.1", 0))
        fake.settimeout(0.05)
        with AutopilotProcess(
            fake.getsockname()[1], workdir / "state", "--no-default-gcs", "--gcs", f"udpout:127.0.0.1:{g.local_port}"
        ) as ap:
            peer, t, sent = None, 0, 0
            deadline = time.monotonic() + 120.0
            g.wait_heartbeat(10.0)
            armed = False
            while sent < datagrams and time.monotonic() < deadline:
                try:
                    _, peer = fake.recvfrom(65535)
                except TimeoutError:
                    if peer is not None:
                        fake.sendto(good(t), peer)
                    continue
                if not armed:
                    fake.sendto(good(t), peer)
                    g.set_mode("GUIDED")
                    g.arm(force=True)
                    armed = True
                    continue
                t += 10_000
                for data in (hostile.step(t), good(max(0, t - 30_000)), hostile.junk(), good(t)):
                    fake.sendto(data, peer)
                    sent += 1
            hb = g.recv("HEARTBEAT", 3.0)
            return {"datagrams": sent, "autopilot_alive": ap.alive(), "still_armed": bool(hb and hb.base_mode & 128)}


# --- floods in a real-time flight -----------------------------------------------------------
def _flood_mission() -> list[MissionItem]:
    rel = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    return [
        MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=5000.0),
        MissionItem(1, rel, M.MAV_CMD_NAV_WAYPOINT, z=0.0),
        MissionItem(2, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=12.0),
        MissionItem(3, rel, M.MAV_CMD_NAV_WAYPOINT, z=0.0),
    ]


def packed_param_requests(sysid: int = 1, frames: int = 4642) -> bytes:
    mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
    one = mav.param_request_list_encode(sysid, 1).pack(mav)
    return one * frames


class _Flood:
    """A thread that attacks ``target`` from 2 s on: "packed" datagrams 3 s apart, or "random" at full speed."""

    def __init__(self, target, attack: str):
        self.target, self.attack, self.sent = target, attack, 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="flood", daemon=True)

    def _run(self) -> None:
        hostile = HostileGcs(seed=31)
        packed = packed_param_requests()
        t0 = time.monotonic()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            while not self._stop:
                t = time.monotonic() - t0
                if self.attack == "packed" and t >= 2.0 + 3.0 * self.sent and self.sent < 3:
                    raw.sendto(packed, self.target)
                    self.sent += 1
                elif self.attack == "random" and 2.0 <= t <= 12.0:
                    raw.sendto(hostile.datagram()[0], self.target)
                    self.sent += 1
                else:
                    time.sleep(0.01)

    def __enter__(self) -> _Flood:
        if self.attack != "none":
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop = True
        if self._thread.is_alive():
            self._thread.join(2.0)


def realtime_flight(workdir: Path, attack: str, seconds: float = 16.0) -> dict:
    """A mission flown in real time (x1) while ``attack`` ("none", "packed", "random") hits the udpin link."""
    workdir.mkdir(parents=True, exist_ok=True)
    truth, stats = workdir / "truth.csv", workdir / "autopilot.json"
    with PlantProcess(*TRIMMED, "--speedup", "1", "--log", str(truth)) as plant, GcsClient("udpin:127.0.0.1:0") as g:  # noqa: SIM117 (the autopilot needs the plant's port)
        with AutopilotProcess(
            plant.port,
            workdir / "state",
            "--no-default-gcs",
            "--no-zenoh",
            "--gcs",
            f"udpout:127.0.0.1:{g.local_port}",
            "--gcs",
            "udpin:127.0.0.1:0",
            "--stats-json",
            str(stats),
        ) as ap:
            g.wait_ready(10.0)
            g.mission_upload(_flood_mission())
            g.set_mode("AUTO")
            g.arm()
            flood = _Flood(("127.0.0.1", ap.listening_port()), attack)
            t0 = time.monotonic()
            with flood:  # the ground station keeps reading meanwhile
                while time.monotonic() - t0 < seconds:
                    g.recv(None, 0.02)
            sent = flood.sent
            reached = sorted({r.seq for r in g.reached})
            texts = list(g.statustexts)
            ap.stop()
    doc = json.loads(stats.read_text())
    return {
        "columns": load_truth_log(truth),
        "gap": doc.get("command_gap", {}),
        "reached": reached,
        "statustexts": texts,
        "sent": sent,
        "faults": doc.get("faults", {}),
    }


def floods(workdir: Path) -> dict:
    clean = realtime_flight(workdir / "clean", "none")
    out = {}
    for attack in ("packed", "random"):
        r = realtime_flight(workdir / attack, attack)
        n = min(len(r["columns"]["alt_m"]), len(clean["columns"]["alt_m"]))
        dh = float(np.nanmax(np.abs(r["columns"]["alt_m"][:n] - clean["columns"]["alt_m"][:n])))
        out[attack] = {
            "datagrams": r["sent"],
            "gap_max_ms": r["gap"].get("max_ms"),
            "gap_p99_ms": r["gap"].get("p99_ms"),
            "alt_diff_max_m": dh,
            "mission_completed": 3 in r["reached"],
            "failsafes": [t for t in r["statustexts"] if "failsafe" in t.lower() or "lost" in t.lower()],
        }
    out["clean"] = {
        "gap_max_ms": clean["gap"].get("max_ms"),
        "gap_p99_ms": clean["gap"].get("p99_ms"),
        "mission_completed": 3 in clean["reached"],
    }
    return out


# --- lossy lockstep and determinism ---------------------------------------------------------
def lossy_lockstep(workdir: Path, seconds: float = 20.0) -> dict:
    clean = lockstep_flight(workdir / "clean", seconds=seconds)
    lossy = lockstep_flight(
        workdir / "lossy",
        seconds=seconds,
        impairment=Impairment(**{k: getattr(LOSSY, k) for k in ("loss", "duplicate", "reorder", "delay_s", "seed")}),
    )
    return {
        "impairment": {"loss": LOSSY.loss, "duplicate": LOSSY.duplicate, "reorder": LOSSY.reorder},
        "clean_steps_per_s": seconds / 0.01 / clean["wall_s"],
        "lossy_steps_per_s": seconds / 0.01 / lossy["wall_s"],
        "speed_ratio": clean["wall_s"] / lossy["wall_s"],
        "identical_truth": identical_logs(clean["columns"], lossy["columns"]),
        "resends": lossy["stats"]["sim_link"]["resends"],
        "counts": lossy["impairment"],
    }


def determinism(workdir: Path, seconds: float = 60.0) -> dict:
    idle = lockstep_flight(workdir / "idle", seconds=seconds, noise="paper")
    loaded = lockstep_flight(workdir / "loaded", seconds=seconds, noise="paper", hogs=2)
    fb = lambda r: (r["stats"].get("controller") or {}).get("fallbacks")
    return {
        "controller": "csdre_manifold",
        "noise": "paper",
        "seconds": seconds,
        "identical_truth": identical_logs(idle["columns"], loaded["columns"]),
        "fallbacks_idle": fb(idle),
        "fallbacks_loaded": fb(loaded),
        "wall_idle_s": idle["wall_s"],
        "wall_loaded_s": loaded["wall_s"],
    }


# --- acknowledged means durable ---------------------------------------------------------------
BURST = 20  # PARAM_SETs sent at once, without waiting for their echoes
BURST_PARAM = "LQR_Q_V"
PATIENCE_S = 120.0  # deadlines that only end a hang: every verdict here is about the disk, not speed


def _kill_after(ap: AutopilotProcess) -> None:
    """SIGKILL: no handler runs, no writer is flushed; what is on disk is what a power cut leaves."""
    os.kill(ap.proc.pid, signal.SIGKILL)
    ap.proc.wait(10.0)
    ap.stop()


def _stored_params(state: Path) -> dict | None:
    """The parameter file as a restart reads it (None: torn, unreadable)."""
    path = state / "params.json"
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except ValueError:
        return None


def _stored_mission(state: Path) -> list | None:
    path = state / "mission.json"
    if not path.exists():
        return []
    try:
        return [MissionItem(**d) for d in json.loads(path.read_text())]
    except (ValueError, TypeError):
        return None


def _param_burst(g: GcsClient, ap: AutopilotProcess, base: float, rng: random.Random) -> tuple[float | None, list]:
    """BURST sets of BURST_PARAM (base + 1, + 2, ...) sent at once; SIGKILL after a random echo among them.
    Returns (the last value acknowledged, the values sent)."""
    ptype = g.param_get(BURST_PARAM, retries=int(PATIENCE_S)).type
    values = [base + i + 1 for i in range(BURST)]
    kill_after = rng.randint(1, BURST)
    for v in values:
        g.mav.param_set_send(g.ts, g.tc, BURST_PARAM.encode(), v, ptype)
    acked, echoes = None, 0
    deadline = time.monotonic() + PATIENCE_S
    while echoes < kill_after and time.monotonic() < deadline:
        msg = g.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if msg is not None and msg.param_id == BURST_PARAM and msg.param_value in values:
            acked, echoes = msg.param_value, echoes + 1
    _kill_after(ap)  # right after the echo: before anything else the vehicle does
    return acked, values


def durable_acks(workdir: Path, kills: int = 50, seed: int = 7) -> dict:
    """``kills`` SIGKILLs of the autopilot right after acknowledgements (see the module's docstring)."""
    rng = random.Random(seed)
    state = workdir / "state"
    rows = []
    with PlantProcess(*TRIMMED) as plant:
        for k in range(kills):
            ap = AutopilotProcess(plant.port, state, "--no-default-gcs", "--no-zenoh", "--gcs", "udpin:127.0.0.1:0")
            try:
                with GcsClient(f"udpout:127.0.0.1:{ap.listening_port()}") as g:
                    g.wait_heartbeat(PATIENCE_S)
                    if k % 2 == 0:
                        acked, sent = _param_burst(g, ap, 1000.0 * (k + 1), rng)
                        stored = _stored_params(state)
                        value = None if stored is None else stored.get(BURST_PARAM)
                        lost = acked is not None and (value is None or value < acked or value not in sent)
                        rows.append(
                            {
                                "kind": "param burst",
                                "acknowledged": acked,
                                "stored": value,
                                "torn": stored is None,
                                "lost": bool(lost),
                            }
                        )
                    else:
                        items = _small_mission()[:2] + [
                            MissionItem(2, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=float(k))
                        ]
                        g.mission_upload(items)  # returns on the MISSION_ACK
                        _kill_after(ap)
                        mission = _stored_mission(state)
                        rows.append(
                            {
                                "kind": "mission upload",
                                "acknowledged": k,
                                "torn": mission is None,
                                "stored": None if not mission else mission[-1].param1,
                                "lost": mission is None or mission != [it.renumbered(i) for i, it in enumerate(items)],
                            }
                        )
            finally:
                ap.stop()
    lost = [r for r in rows if r["lost"]]
    return {
        "kills": len(rows),
        "param_bursts": sum(r["kind"] == "param burst" for r in rows),
        "uploads": sum(r["kind"] == "mission upload" for r in rows),
        "burst": BURST,
        "acknowledged_lost": len(lost),
        "torn_files": sum(r["torn"] for r in rows),
        "lost": lost[:10],
    }


def gcs_cli(*argv: str) -> subprocess.Popen:
    """``morph-gcs`` as a child, as a user runs it (text stdout and stderr piped)."""
    return subprocess.Popen(
        [sys.executable, "-m", "gcs_tools.cli", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def until_line(proc: subprocess.Popen, needle: str, timeout_s: float = 60.0) -> bool:
    """Read ``proc``'s stdout until a line holds ``needle`` (False: it ended or the time ran out first)."""
    found = threading.Event()

    def read():
        assert proc.stdout is not None  # started with stdout=PIPE
        for line in proc.stdout:
            if needle in line:
                found.set()
                break
        for _ in proc.stdout:  # keep draining: a full pipe would block it
            pass

    threading.Thread(target=read, daemon=True).start()
    return found.wait(timeout_s)


class _LostRun(TypedDict, total=False):
    """One run of :func:`vehicle_lost` (``exited_s`` only when the command got as far as the kill)."""

    command: Required[str]
    reported_s: Required[float | None]
    exit: Required[int | None]
    line: Required[str]
    exited_s: float


def vehicle_lost(workdir: Path, runs: int = 3) -> dict:
    """Wall seconds from a SIGKILL of the autopilot to ``watch``'s and ``fly``'s report of it (and their exit)."""
    long = [
        MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=5000.0),
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=3000.0),
    ]
    from ..client.missionfile import save_mission

    mission_path = save_mission(long, workdir / "long.waypoints")
    rows: list[_LostRun] = []
    for k in range(runs):
        for command, ready, argv in (
            ("watch", "LOITER", ["watch", "--rate", "5"]),
            ("fly", "armed in AUTO", ["fly", str(mission_path)]),
        ):
            with PlantProcess(*TRIMMED) as plant:
                ap = AutopilotProcess(
                    plant.port,
                    workdir / f"state-{command}-{k}",
                    "--no-default-gcs",
                    "--no-zenoh",
                    "--gcs",
                    "udpin:127.0.0.1:0",
                )
                proc = gcs_cli("--connect", f"udpout:127.0.0.1:{ap.listening_port()}", "--timeout", "10", *argv)
                try:
                    if not until_line(proc, ready):
                        rows.append({"command": command, "reported_s": None, "exit": proc.poll(), "line": ""})
                        continue
                    said: list[tuple[float, str]] = []
                    reader = threading.Thread(
                        target=lambda said=said, proc=proc: said.extend(
                            (time.monotonic(), ln.strip()) for ln in proc.stderr
                        ),
                        daemon=True,
                    )
                    reader.start()
                    os.kill(ap.proc.pid, signal.SIGKILL)
                    t_kill = time.monotonic()
                    code = proc.wait(30.0)
                    exited = time.monotonic() - t_kill
                    reader.join(5.0)
                    lost = [(t, ln) for t, ln in said if "lost" in ln]
                    rows.append(
                        {
                            "command": command,
                            "reported_s": lost[0][0] - t_kill if lost else None,
                            "exited_s": exited,
                            "exit": code,
                            "line": lost[0][1] if lost else (said[-1][1] if said else ""),
                        }
                    )
                finally:
                    proc.kill()
                    proc.wait()
                    ap.stop()
    times = [r["reported_s"] for r in rows if r["reported_s"] is not None]
    exits = [r["exited_s"] for r in rows if r.get("exited_s") is not None]
    return {
        "runs": rows,
        "max_s": max(times) if len(times) == len(rows) else None,
        "median_s": float(np.median(times)) if times else None,
        "exit_max_s": max(exits) if exits else None,
        "all_exit_1": all(r["exit"] == 1 for r in rows),
        "goal_s": 3.0,
    }


def run(datagrams: int = 100_000) -> dict:
    with tempfile.TemporaryDirectory(prefix="morph-reliability-") as tmp_name:
        tmp = Path(tmp_name)
        print("bench reliability: hostile datagrams on the GCS links", flush=True)
        gcs = hostile_gcs(tmp / "gcs", datagrams)
        print("bench reliability: hostile datagrams on the sim link, both ends", flush=True)
        plant_side = hostile_plant_side(datagrams)
        ap_side = hostile_autopilot_sim_side(tmp / "sim", datagrams)
        print("bench reliability: floods in a real-time flight", flush=True)
        flood = floods(tmp / "flood")
        print("bench reliability: lossy lockstep", flush=True)
        lossy = lossy_lockstep(tmp / "lossy")
        print("bench reliability: lockstep on an idle and a loaded machine", flush=True)
        det = determinism(tmp / "det")
        print("bench reliability: the bad-bundle corpus, at start and over zenoh", flush=True)
        bundles = model_acceptance.run(tmp / "bundles")
        print("bench reliability: 50 SIGKILLs right after acknowledgements", flush=True)
        durable = durable_acks(tmp / "durable")
        print("bench reliability: the autopilot killed under watch and fly", flush=True)
        lost = vehicle_lost(tmp / "lost")
    return {
        "benchmark": "reliability",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "hostile": {"gcs": gcs, "plant_side": plant_side, "autopilot_sim_side": ap_side},
        "floods": flood,
        "lossy_lockstep": lossy,
        "determinism": det,
        "bad_bundles": bundles,
        "durable_acks": durable,
        "vehicle_lost": lost,
        "goals": {"gap_max_ms": GOAL_GAP_MS, "alt_diff_m": GOAL_ALT_M, "lossy_speed_ratio": GOAL_LOSSY_SPEED},
    }


def _s(value) -> str:
    return "never" if value is None else f"{value:.2f} s"


def markdown(r: dict) -> str:
    h = r["hostile"]
    g = h["gcs"]
    lines = [
        f"Reliability benchmark, {r['date']}, {r['machine']['cpus']} CPUs",
        "",
        "| link | hostile datagrams | valid-CRC frames per handled type (min) | survived |",
        "| --- | --- | --- | --- |",
    ]
    for link, v in g["per_link"].items():
        lines.append(
            f"| GCS {link} | {v['datagrams']} | {v['valid_frames_min_per_type']} | "
            f"{'yes' if g['autopilot_alive'] else 'NO'} |"
        )
    lines.append(
        f"| sim link, plant end | {h['plant_side']['datagrams']} | - | "
        f"{'yes' if h['plant_side']['plant_alive'] else 'NO'} |"
    )
    lines.append(
        f"| sim link, autopilot end | {h['autopilot_sim_side']['datagrams']} | - | "
        f"{'yes' if h['autopilot_sim_side']['autopilot_alive'] else 'NO'} |"
    )
    lines += [
        "",
        f"After the GCS barrage: parameters unchanged {g['params_unchanged']}, mission unchanged "
        f"{g['mission_unchanged']}, armed and flying {g['armed_and_flying']}.",
        "",
        "| flood (real time, x1) | datagrams | largest gap between control steps | p99 gap "
        "| altitude vs unattacked | mission completed | failsafes |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    f = r["floods"]
    lines.append(
        f"| none | 0 | {f['clean']['gap_max_ms']:.1f} ms | {f['clean']['gap_p99_ms']:.1f} ms | - | "
        f"{f['clean']['mission_completed']} | - |"
    )
    for name in ("packed", "random"):
        v = f[name]
        lines.append(
            f"| {name} | {v['datagrams']} | {v['gap_max_ms']:.1f} ms | {v['gap_p99_ms']:.1f} ms | "
            f"{v['alt_diff_max_m']:.3f} m | {v['mission_completed']} | {', '.join(v['failsafes']) or 'none'} |"
        )
    ls, d = r["lossy_lockstep"], r["determinism"]
    lines += [
        "",
        f"Flood goals: gap <= {r['goals']['gap_max_ms']:g} ms, altitude within "
        f"{r['goals']['alt_diff_m']:g} m. 'packed': one datagram of 4642 PARAM_REQUEST_LIST frames, three "
        "times 3 s apart; 'random': hostile datagrams at full speed for 10 s.",
        "",
        "| lockstep | steps/s | speed vs clean | truth log identical |",
        "| --- | --- | --- | --- |",
        f"| clean | {ls['clean_steps_per_s']:.0f} | 1 | - |",
        f"| {ls['impairment']['loss']:.0%} loss, {ls['impairment']['duplicate']:.0%} duplicated, "
        f"{ls['impairment']['reorder']:.0%} reordered | {ls['lossy_steps_per_s']:.0f} | "
        f"{ls['speed_ratio']:.2f} | {ls['identical_truth']} |",
        "",
        f"Determinism ({d['controller']}, noise {d['noise']}, {d['seconds']:g} s): idle vs two CPU-burning "
        f"processes beside it: truth logs identical {d['identical_truth']}, fallbacks {d['fallbacks_idle']} "
        f"and {d['fallbacks_loaded']} (wall {d['wall_idle_s']:.1f} s and {d['wall_loaded_s']:.1f} s).",
    ]
    if "bad_bundles" in r:
        lines += [""] + model_acceptance.markdown(r["bad_bundles"])
    if "durable_acks" in r:
        da = r["durable_acks"]
        lines += [
            "",
            f"Acknowledged means durable: {da['kills']} SIGKILLs of the autopilot right after an "
            f"acknowledgement ({da['param_bursts']} during bursts of {da['burst']} PARAM_SETs, after a random "
            f"echo; {da['uploads']} right after an upload's MISSION_ACK): {da['acknowledged_lost']} acknowledged "
            f"values lost, {da['torn_files']} torn files (goal 0 and 0).",
        ]
    if "vehicle_lost" in r:
        vl = r["vehicle_lost"]
        lines += [
            "",
            f"A vehicle gone is said: the autopilot killed under `watch` and `fly`, {len(vl['runs'])} runs: "
            f"the loss reported after {vl['median_s']:.2f} s median, {_s(vl['max_s'])} at most (goal "
            f"{vl['goal_s']:g} s), the process gone after {_s(vl['exit_max_s'])} at most; exit code 1 every "
            f"time: {vl['all_exit_1']}.",
        ]
    return "\n".join(lines) + "\n"
