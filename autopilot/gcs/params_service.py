"""The parameter microservice: list, read by name or index, set with echo."""
from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from ..params import ParamError, ParamStore, encode_value, decode_value

M = mavlink


class ParamService:
    """Integers go out C-cast (ArduPilot's encoding, announced in AUTOPILOT_VERSION)."""

    bytewise = False

    def __init__(self, params: ParamStore, outbox):
        self.params = params
        self.out = outbox

    def value_msg(self, name: str):
        spec = self.params.by_name[name]
        return M.MAVLink_param_value_message(
            name.encode(), encode_value(spec, self.params.get(name), self.bytewise),
            spec.type, len(self.params), self.params.index[name])

    def handle(self, link, msg) -> bool:
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            for spec in self.params.specs:
                self.out.reply(link, self.value_msg(spec.name))
        elif kind == "PARAM_REQUEST_READ":
            name = self._name_of(msg)
            if name is not None:
                self.out.reply(link, self.value_msg(name))
        elif kind == "PARAM_SET":
            self._set(link, msg)
        else:
            return False
        return True

    def _name_of(self, msg) -> str | None:
        if 0 <= msg.param_index < len(self.params):
            return self.params.specs[msg.param_index].name
        if msg.param_index == -1 or msg.param_index >= len(self.params):
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            name = name.rstrip("\x00")
            return name if name in self.params.by_name else None
        return None

    def _set(self, link, msg) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
        name = name.rstrip("\x00")
        spec = self.params.by_name.get(name)
        if spec is None:
            self.out.statustext(M.MAV_SEVERITY_WARNING, f"unknown parameter {name[:30]}", link)
            return
        try:
            value = decode_value(spec, msg.param_value, msg.param_type, self.bytewise)
            self.params.set(name, value)
        except (ParamError, ValueError, OverflowError) as exc:
            # Answer with the unchanged value: that is how a GCS learns the set failed.
            self.out.statustext(M.MAV_SEVERITY_WARNING, str(exc)[:50], link)
            self.out.reply(link, self.value_msg(name))
            return
        self.out.broadcast(self.value_msg(name))
