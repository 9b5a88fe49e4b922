"""GCS-side wire conventions shared by the autopilot (encode) and the tools (decode).

SERVO_OUTPUT_RAW channels follow ArduPlane's default servo functions where
one exists, and the span gets a channel of its own:

    servo2 elevator   1000..2000 us <-> -0.7..+0.7 rad (1500 = 0)
    servo3 throttle   1000..2000 us <-> 0..100 %
    servo5 span       1000..2000 us <-> xi 0..1
    servo1, servo4    1500 (aileron, rudder: not modelled)

Modes are ArduPlane's custom_mode numbers so every ground station names them.
Pilot input (RC channels 2 pitch, 3 throttle) uses the same PWM range, and
STATUSTEXTs longer than 50 bytes go out in chunks that both sides agree on.
"""

from __future__ import annotations

from .simlink import ELEVATOR_FULL_SCALE_RAD

ELEVATOR_SERVO, THROTTLE_SERVO, SPAN_SERVO = 2, 3, 5
PWM_MIN_US, PWM_MAX_US, PWM_MID_US = 1000, 2000, 1500


MODES = {"MANUAL": 0, "AUTO": 10, "RTL": 11, "LOITER": 12, "GUIDED": 15}
MODE_NAMES = {v: k for k, v in MODES.items()}
# NAMED_VALUE_FLOAT sent with every event's SYSTEM_TIME: the plant's simulated time (s, the truth
# log's time_s) at that time_boot_ms. The boot clock also counts the wall time the plant was held.
SIM_TIME_NAME = "SIM_TIME_S"


def stick_to_pwm(frac: float) -> int:
    """A centred stick or surface, -1..1 -> 1000..2000 us (1500 centred)."""
    return round(PWM_MID_US + max(-1.0, min(1.0, frac)) * (PWM_MAX_US - PWM_MID_US))


def pwm_to_stick(pwm_us: float) -> float:
    return (pwm_us - PWM_MID_US) / (PWM_MAX_US - PWM_MID_US)


def lever_to_pwm(frac: float) -> int:
    """A lever from its stop, 0..1 -> 1000..2000 us (throttle, span)."""
    return round(PWM_MIN_US + max(0.0, min(1.0, frac)) * (PWM_MAX_US - PWM_MIN_US))


def pwm_to_lever(pwm_us: float) -> float:
    return (pwm_us - PWM_MIN_US) / (PWM_MAX_US - PWM_MIN_US)


def elevator_to_pwm(elevator_rad: float) -> int:
    return stick_to_pwm(elevator_rad / ELEVATOR_FULL_SCALE_RAD)


def pwm_to_elevator(pwm_us: int) -> float:
    return pwm_to_stick(pwm_us) * ELEVATOR_FULL_SCALE_RAD


def throttle_to_pwm(throttle_pct: float) -> int:
    return lever_to_pwm(throttle_pct / 100.0)


def pwm_to_throttle(pwm_us: int) -> float:
    return pwm_to_lever(pwm_us) * 100.0


def span_to_pwm(xi: float) -> int:
    return lever_to_pwm(xi)


def pwm_to_span(pwm_us: int) -> float:
    return pwm_to_lever(pwm_us)


# --- pilot input (RC channels): the sticks a GCS sends by RC_CHANNELS_OVERRIDE or MANUAL_CONTROL ---
ROLL_CHANNEL, PITCH_CHANNEL, THROTTLE_CHANNEL, YAW_CHANNEL = 1, 2, 3, 4
RC_UNUSED = 65535  # RC_CHANNELS: a channel that is not received


# --- STATUSTEXT: texts longer than one frame go out in chunks (MAVLink 2 id / chunk_seq) ---
STATUSTEXT_CHUNK = 50  # bytes of text in one STATUSTEXT
STATUSTEXT_MAX = 250  # longer texts are cut (five chunks)


def statustext_chunks(text: str) -> list[bytes]:
    """The chunks one text goes out in. A text of one chunk is sent with id 0; a longer one in
    chunks of 50 bytes with one id, the last shorter than 50 (an empty chunk ends a text whose
    length is a multiple of 50), because receivers take a short chunk as the end."""
    data = text.encode("ascii", "replace")[:STATUSTEXT_MAX]
    if len(data) <= STATUSTEXT_CHUNK:
        return [data]
    chunks = [data[i : i + STATUSTEXT_CHUNK] for i in range(0, len(data), STATUSTEXT_CHUNK)]
    if len(chunks[-1]) == STATUSTEXT_CHUNK:
        chunks.append(b"")
    return chunks


class StatustextAssembler:
    """Puts chunked STATUSTEXTs back together (the receiving side of :func:`statustext_chunks`).

    ``add(msg)`` returns the whole text once it is complete (at once for id 0), else None.
    Unfinished texts are kept per (system, component, id), at most ``max_pending`` of them; an
    incomplete one is dropped when the same id starts again or when it is the oldest."""

    def __init__(self, max_pending: int = 16):
        self.max_pending = max_pending
        self._pending: dict[tuple, dict[int, str]] = {}

    def add(self, msg) -> str | None:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")
        text = text.split("\x00", 1)[0]
        text_id = getattr(msg, "id", 0) if hasattr(msg, "chunk_seq") else 0
        if text_id == 0:
            return text
        key = (msg.get_srcSystem(), msg.get_srcComponent(), text_id)
        seq = msg.chunk_seq
        chunks = self._pending.get(key)
        if chunks is None or seq == 0:
            if len(self._pending) >= self.max_pending and key not in self._pending:
                del self._pending[next(iter(self._pending))]
            chunks = self._pending[key] = {}
        chunks[seq] = text
        last = max((s for s, t in chunks.items() if len(t) < STATUSTEXT_CHUNK), default=None)
        if last is None or any(s not in chunks for s in range(last + 1)):
            return None
        del self._pending[key]
        return "".join(chunks[s] for s in range(last + 1))
