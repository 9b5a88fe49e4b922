"""GCS-side wire conventions shared by the autopilot (encode) and the tools (decode).

SERVO_OUTPUT_RAW channels follow ArduPlane's default servo functions where
one exists, and the span gets a channel of its own:

    servo2 elevator   1000..2000 us <-> -0.7..+0.7 rad (1500 = 0)
    servo3 throttle   1000..2000 us <-> 0..100 %
    servo5 span       1000..2000 us <-> xi 0..1
    servo1, servo4    1500 (aileron, rudder: not modelled)

Modes are ArduPlane's custom_mode numbers so every ground station names them.
"""
from __future__ import annotations

from .simlink import ELEVATOR_FULL_SCALE_RAD

ELEVATOR_SERVO, THROTTLE_SERVO, SPAN_SERVO = 2, 3, 5
PWM_MIN_US, PWM_MAX_US, PWM_MID_US = 1000, 2000, 1500


MODES = {"MANUAL": 0, "AUTO": 10, "RTL": 11, "LOITER": 12, "GUIDED": 15}
MODE_NAMES = {v: k for k, v in MODES.items()}


def elevator_to_pwm(elevator_rad: float) -> int:
    frac = max(-1.0, min(1.0, elevator_rad / ELEVATOR_FULL_SCALE_RAD))
    return round(PWM_MID_US + frac * (PWM_MAX_US - PWM_MID_US))


def pwm_to_elevator(pwm_us: int) -> float:
    return (pwm_us - PWM_MID_US) / (PWM_MAX_US - PWM_MID_US) * ELEVATOR_FULL_SCALE_RAD


def throttle_to_pwm(throttle_pct: float) -> int:
    frac = max(0.0, min(1.0, throttle_pct / 100.0))
    return round(PWM_MIN_US + frac * (PWM_MAX_US - PWM_MIN_US))


def pwm_to_throttle(pwm_us: int) -> float:
    return (pwm_us - PWM_MIN_US) / (PWM_MAX_US - PWM_MIN_US) * 100.0


def span_to_pwm(span: float) -> int:
    frac = max(0.0, min(1.0, span))
    return round(PWM_MIN_US + frac * (PWM_MAX_US - PWM_MIN_US))


def pwm_to_span(pwm_us: int) -> float:
    return (pwm_us - PWM_MIN_US) / (PWM_MAX_US - PWM_MIN_US)
