"""The autopilot's sim-link client: its plant's steps only, in order, once; commands re-sent when lost."""

import socket
import time

import pytest

from autopilot.plant_link import RESEND_MAX_S, RESEND_MIN_S, PlantLink
from morph_core.simlink import (
    PLANT_COMPONENT_ID,
    PLANT_SYSTEM_ID,
    ActuatorCommand,
    PlantIdentity,
    SimState,
    encode_identity,
    encode_state,
    new_mavlink,
    parse_datagram,
)


def step_bytes(t_us: int, run: int = 1, ids=(PLANT_SYSTEM_ID, PLANT_COMPONENT_ID)) -> bytes:
    mav = new_mavlink(*ids)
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
    return b"".join(encode_state(mav, s, encode_identity(mav, PlantIdentity(run, True))))


@pytest.fixture
def link():
    plant = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    plant.bind(("127.0.0.1", 0))
    pl = PlantLink(f"udpout:127.0.0.1:{plant.getsockname()[1]}", 1, 1)
    pl.hello()
    _, addr = plant.recvfrom(65535)  # learn the autopilot's address, as the plant does
    yield pl, plant, addr
    pl.close()
    plant.close()


def read(pl):
    time.sleep(0.02)
    return pl.read(time.monotonic())[0]


def test_steps_only_from_the_plant_address_and_ids(link):
    pl, plant, addr = link
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        stranger.sendto(step_bytes(10_000), addr)  # right content, wrong address
    plant.sendto(step_bytes(10_000, ids=(77, 25)), addr)  # right address, wrong system id
    assert read(pl) == []
    assert pl.assembler.foreign_frames == 4
    plant.sendto(step_bytes(10_000), addr)
    assert [s.time_us for s in read(pl)] == [10_000]


def test_old_and_duplicate_steps_are_dropped_and_a_new_run_is_a_restart(link):
    pl, plant, addr = link
    for t in (10_000, 20_000, 20_000, 10_000, 30_000):
        plant.sendto(step_bytes(t), addr)
    assert [s.time_us for s in read(pl)] == [10_000, 20_000, 30_000]
    assert pl.stale_steps == 2 and pl.restarts == 0
    plant.sendto(step_bytes(0, run=2), addr)  # a restarted plant: time back at 0
    assert [s.time_us for s in read(pl)] == [0]
    assert pl.restarts == 1


def test_a_command_is_resent_until_a_newer_step_comes(link):
    pl, plant, addr = link
    plant.settimeout(1.0)
    plant.sendto(step_bytes(0), addr)
    read(pl)
    now = time.monotonic()
    pl.send_command(ActuatorCommand(-0.289, 42.62, 0.2), 0, now, armed=True)
    first, _ = plant.recvfrom(65535)
    assert RESEND_MIN_S <= pl.resend_timeout_s <= RESEND_MAX_S
    pl.resend_due(now + RESEND_MAX_S)  # the step was lost: again
    again, _ = plant.recvfrom(65535)
    assert again == first and pl.resends == 1
    msg = parse_datagram(new_mavlink(1, 25), again)[0]
    assert msg.get_type() == "HIL_ACTUATOR_CONTROLS" and msg.time_usec == 0
    plant.sendto(step_bytes(10_000), addr)
    assert len(read(pl)) == 1
    pl.resend_due(time.monotonic() + 1.0)  # answered: nothing pending
    assert pl.resends == 1 and pl.next_deadline() is None


def test_random_loss_is_resent_at_the_base_timeout_and_only_a_long_silence_backs_off(link):
    """Loss on a sim link is random: the first re-sends keep the round-trip timeout; from the
    RESENDS_BEFORE_BACKOFF-th one on it doubles (a paused or vanished plant), up to RESEND_MAX_S."""
    from autopilot.plant_link import RESENDS_BEFORE_BACKOFF

    pl, plant, addr = link
    plant.sendto(step_bytes(0), addr)
    read(pl)
    now = 100.0
    pl.send_command(ActuatorCommand(-0.289, 42.62, 0.2), 0, now, armed=True)
    base = pl.resend_timeout_s
    timeouts = []
    for _ in range(12):
        now = pl.next_deadline()
        pl.resend_due(now)
        timeouts.append(pl.resend_timeout_s)
    k = RESENDS_BEFORE_BACKOFF - 1
    assert timeouts[:k] == [base] * k
    assert timeouts[k] == pytest.approx(min(2 * base, RESEND_MAX_S))
    assert timeouts[-1] == RESEND_MAX_S and pl.resends == 12
    plant.sendto(step_bytes(10_000), addr)  # answered: back to the base
    read(pl)
    assert pl.resend_timeout_s == base
