"""The parameter microservice: list (streamed), read by name or index, set with echo.

A list request starts a stream on its link: PARAM_STREAM_PER_TICK values per
housekeeping tick (2 ms), so a 48-parameter list takes ~50 ms and never
delays a control step; a repeated request restarts that link's stream
instead of queueing another copy.

The echo of a set is the ground station's proof that the value is stored: it
goes out only once the parameter file holding it is on disk (the store's
background writer calls back, :func:`morph_core.atomic.after_saved`), while the
value is in effect at once. A write that fails is said by STATUSTEXT, and the
echo still tells the value in effect.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.atomic import after_saved

from ..params import ParamError, ParamStore, decode_value, encode_value

M = mavlink
PARAM_STREAM_PER_TICK = 2


class ParamService:
    """Integers go out C-cast (ArduPilot's encoding, announced in AUTOPILOT_VERSION)."""

    bytewise = False

    def __init__(self, params: ParamStore, outbox):
        self.params = params
        self.out = outbox
        self.streams: dict = {}  # link -> index of the next parameter to send

    def value_msg(self, name: str):
        spec = self.params.by_name[name]
        return M.MAVLink_param_value_message(
            name.encode(),
            encode_value(spec, self.params.get(name), self.bytewise),
            spec.type,
            len(self.params),
            self.params.index[name],
        )

    def handle(self, link, msg) -> bool:
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            self.streams[link] = 0
        elif kind == "PARAM_REQUEST_READ":
            name = self._name_of(msg)
            if name is not None:
                self.out.reply(link, self.value_msg(name))
        elif kind == "PARAM_SET":
            self._set(link, msg)
        else:
            return False
        return True

    def tick(self) -> None:
        """Send the echoes whose values reached the disk, then the next values of every running list stream."""
        writer = self.params.writer
        if writer is not None:
            writer.deliver()
        specs = self.params.specs
        for link, index in list(self.streams.items()):
            end = min(index + PARAM_STREAM_PER_TICK, len(specs))
            for spec in specs[index:end]:
                self.out.reply(link, self.value_msg(spec.name))
            if end >= len(specs):
                del self.streams[link]
            else:
                self.streams[link] = end

    @staticmethod
    def _decoded_name(raw) -> str:
        name = raw if isinstance(raw, str) else bytes(raw).decode(errors="replace")
        return name.split("\x00", 1)[0]

    def _name_of(self, msg) -> str | None:
        if 0 <= msg.param_index < len(self.params):
            return self.params.specs[msg.param_index].name
        if msg.param_index == -1 or msg.param_index >= len(self.params):
            name = self._decoded_name(msg.param_id)
            return name if name in self.params.by_name else None
        return None

    def _set(self, link, msg) -> None:
        name = self._decoded_name(msg.param_id)
        spec = self.params.by_name.get(name)
        if spec is None:
            self.out.statustext(M.MAV_SEVERITY_WARNING, f"unknown parameter {name[:30]}", link)
            return
        try:
            value = decode_value(spec, msg.param_value, msg.param_type, self.bytewise)
            self.params.set(name, value)
        except (ParamError, ValueError, OverflowError) as exc:
            # Answer with the unchanged value: that is how a GCS learns the set failed.
            self.out.statustext(M.MAV_SEVERITY_WARNING, str(exc), link)
            self.out.reply(link, self.value_msg(name))
            return
        echo = self.value_msg(name)  # the value acknowledged is the one set now

        def saved(error: str | None) -> None:
            if error is not None:
                self.out.statustext(M.MAV_SEVERITY_ERROR, f"{name} in effect but not saved: {error}", link)
            self.out.broadcast(echo)

        after_saved(self.params, saved)
