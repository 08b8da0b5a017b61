"""Standing events for a view attached mid-run (the dashboard, the Foxglove bridge).

The world answers a query on its events key with the events that still hold: each active
fault's start and each agent lost so far (docs/protocol.md, "Standing events"). A view
that attaches mid-run asks once and may hear the same event live as well, or hear a fault
end live before the answer with its start comes. :class:`StandingFilter` remembers what
was heard live and says whether a standing event is still news: one class for both views
(they had one copy each, and the bridge's dropped a standing ``lost`` event of an agent
one of whose faults had ended without a fault id)."""

from __future__ import annotations

import logging
import threading
from typing import TYPE_CHECKING, Any

from emulator.protocol import Event

_LOG = logging.getLogger("swarmemu.standing")

if TYPE_CHECKING:
    import zenoh

    from emulator.keys import Keys

#: the world's events remembered to know a standing one heard live too (a run has few)
SEEN_EVENTS_KEPT = 10_000
#: wall seconds the world has to answer the attach query
QUERY_TIMEOUT_S = 5.0


def event_key(msg: Event) -> tuple[float, str, int, str]:
    return (msg.t, msg.kind, msg.id, msg.text)


def _fault_end(msg: Event) -> tuple[int, int] | None:
    """(fault id, agent) of a fault's end event with an integer fault id, else None."""
    data = msg.data if isinstance(msg.data, dict) else {}
    fid = data.get("fault")
    if msg.kind == "fault" and data.get("phase") == "end" and type(fid) is int:
        return (fid, msg.id)
    return None


class StandingFilter:
    """Call :meth:`heard` with every event heard live, :meth:`news` with each standing one."""

    def __init__(self, kept: int = SEEN_EVENTS_KEPT) -> None:
        self.kept = kept
        self._seen: dict[tuple[float, str, int, str], None] = {}
        self._ended: set[tuple[int, int]] = set()

    def heard(self, msg: Event) -> None:
        seen = self._seen
        seen[event_key(msg)] = None
        if len(seen) > self.kept:
            del seen[next(iter(seen))]
        end = _fault_end(msg)
        if end is not None:
            self._ended.add(end)

    def news(self, msg: Event) -> bool:
        """A standing event not heard live, and not the start of a fault whose end was."""
        if event_key(msg) in self._seen:
            return False
        data = msg.data if isinstance(msg.data, dict) else {}
        fid = data.get("fault")
        return not (msg.kind == "fault" and type(fid) is int and (fid, msg.id) in self._ended)


def ask_standing(session: zenoh.Session, keys: Keys, on_reply: Any,
                 on_done: Any = None, timeout_s: float = QUERY_TIMEOUT_S) -> None:
    """The attach query: the world's standing events, each to ``on_reply(reply)``, then
    ``on_done()`` once the query is over (every answer in, or ``timeout_s``; a world that
    is not there answers nothing), in a thread of its own."""
    import zenoh

    def ask() -> None:
        try:
            for reply in session.get(keys.events, consolidation=zenoh.ConsolidationMode.NONE,
                                     timeout=timeout_s):
                try:
                    on_reply(reply)
                except Exception:  # one bad answer must not drop the others
                    _LOG.exception("a standing event could not be taken")
        except zenoh.ZError:
            pass
        finally:
            if on_done is not None:
                on_done()

    threading.Thread(target=ask, name="standing-events", daemon=True).start()
