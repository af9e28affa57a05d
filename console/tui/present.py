"""What the hub's state means on the screen, in rows and words; no Textual here.

Pure presenters: a `LiveState` snapshot and the console's clock in, the words and rows a pane
shows out (a cone's state and numbers, the status line, the health table's rows, the alarm
lines, the camera caption). The widgets only draw what these return, so every label the
operator reads (STALE, LOST, *UNACK, ...) is decided here and tested without a terminal.
Styles are Rich style names: emphasis goes with a word or a mark, never colour alone.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from console.tracking.words import IN_ZONE_WORDS, in_zone, words
from console.tui.client import ConeGeometry, LiveState
from worker.protocol import HEARTBEAT_S

STALE_SHOWN_S = 1.0  # a cone or camera whose newest data is older than this is shown STALE
HEALTH_STALE_S = 3 * HEARTBEAT_S  # three heartbeats missed
QUALITY_WORDS = {
    "fused": "BOTH PAIRS",
    "single": "ONE PAIR",
    "derived": "DERIVED",
    "disputed": "DISPUTED",
}
ALERT_STATES = ("LOST", "STALE", "DISPUTED")
PRIORITY_WORDS = {1: "HIGH", 2: "MED ", 3: "LOW ", 4: "INFO"}

Line = tuple[str, str]  # (text, Rich style)


def _fit(phrase: str, width: int) -> str:
    """'0.28 m to starboard' as '0.28 m starboard' where the panel is narrow."""
    return phrase if len(phrase) <= width else phrase.replace(" to ", " ")


def _short(source: str, width: int = 18) -> str:
    """A source as it fits a column: sim://c2-p8?model=half... as sim://c2-p8…"""
    source = source.split("?")[0] if len(source) > width else source
    return source if len(source) <= width else source[: width - 1] + "…"


def _num(v, fmt: str, none: str = "-") -> str:
    return format(v, fmt) if isinstance(v, int | float) and math.isfinite(v) else none


def _clock(t_s: float) -> str:
    return time.strftime("%H:%M:%S", time.localtime(t_s))


# ---------------------------------------------------------------- a cone


@dataclass(frozen=True)
class ConeView:
    """Everything a cone panel shows, worked out once."""

    name: str
    state: str  # BOTH PAIRS, ONE PAIR, DERIVED, DISPUTED, LOST, STALE, WAITING
    dx_m: float | None = None
    dy_m: float | None = None
    dz_m: float | None = None
    clearance_m: float | None = None
    travel_m: float | None = None
    sigma_m: tuple[float, float, float] | None = None
    inside: bool = False  # horizontal offset + 2 sigma within the tolerance (words.in_zone)
    entered: bool = False
    age_s: float | None = None
    cameras: tuple[str, ...] = ()
    rejected: tuple[str, ...] = ()

    @property
    def horizontal_m(self) -> float | None:
        if self.dx_m is None or self.dy_m is None:
            return None
        return math.hypot(self.dx_m, self.dy_m)

    @property
    def usable(self) -> bool:
        return self.state not in ("LOST", "STALE", "WAITING") and self.dx_m is not None


def cone_view(state: LiveState, geom: ConeGeometry, now_s: float) -> ConeView:
    entry = state.cones.get(geom.name)
    if entry is None:
        return ConeView(geom.name, "WAITING" if state.last_message_s is None else "LOST")
    b = entry.body
    age = state.age_s(float(b["t_s"]), now_s)
    dx, dy, dz = (float(v) for v in b["offset_m"])
    sigma = tuple(float(v) for v in b.get("sigma_m") or (math.nan,) * 3)
    clearance = b.get("clearance_m")
    travel = b.get("travel_m")
    quality = str(b.get("quality", ""))
    label = "STALE" if age > STALE_SHOWN_S else QUALITY_WORDS.get(quality, quality.upper() or "?")
    return ConeView(
        geom.name,
        label,
        dx,
        dy,
        dz,
        float(clearance) if isinstance(clearance, int | float) else dz - geom.s_m,
        float(travel) if isinstance(travel, int | float) else dz,
        sigma,  # type: ignore[arg-type]
        inside=label not in ("STALE", "DISPUTED")
        and in_zone(dx, dy, sigma[0], sigma[1], geom.tolerance_m),  # offset + 2 sigma
        entered=bool(b.get("entered", False)),
        age_s=age,
        cameras=tuple(b.get("cameras") or ()),
        rejected=tuple(b.get("rejected") or ()),
    )


def heading(state: LiveState, now_s: float) -> tuple[float | None, tuple[float, float] | None]:
    """The newest fresh heading and tilt any cone message carries."""
    best: tuple[float, float | None, tuple | None] | None = None
    for entry in state.cones.values():
        b = entry.body
        t = float(b["t_s"])
        if state.age_s(t, now_s) > STALE_SHOWN_S or b.get("heading_deg") is None:
            continue
        if best is None or t > best[0]:
            tilt = b.get("tilt_deg")
            best = (t, float(b["heading_deg"]), tuple(tilt) if tilt else None)
    if best is None:
        return None, None
    return best[1], best[2]  # type: ignore[return-value]


@dataclass(frozen=True)
class ConeWords:
    """What a cone panel says: the clearance first (a label and the number, drawn large), then
    the state in words, then the offset in the crew's words and, on a wide panel, the details."""

    clearance_label: str  # "clearance", "clearance ENTERED", "clearance unknown"
    clearance: str | None  # "+0.30" (metres), None when there is no fresh value
    head: Line
    lines: list[Line]


def clearance_words(view: ConeView) -> tuple[str, str | None]:
    """H - h - s, the cone tip's height above the bucket (entry at 0): the one vertical number.
    Only a fresh value is given: an old one read large would be read as now."""
    if not view.usable or view.clearance_m is None or not math.isfinite(view.clearance_m):
        return "clearance unknown", None
    value = (
        f"{view.clearance_m:+.2f}" if abs(view.clearance_m) < 100 else f"{view.clearance_m:+.0f}"
    )
    return ("clearance ENTERED" if view.entered else "clearance"), value


def cone_words(view: ConeView, compact: bool, width: int) -> ConeWords:
    """The words of a cone panel `width` characters wide; the details (dx, dy, dz, travel, 1σ,
    its sources) only where the panel is wide."""
    label, value = clearance_words(view)
    if view.inside and view.usable:
        # IN ZONE decides on the offset plus 2 sigma (tracking/words.py); said where it fits
        fits = [t for t in (f"◉ {IN_ZONE_WORDS}: {view.state}", f"◉ IN ZONE: {view.state}",
                            f"◉ {IN_ZONE_WORDS}") if len(t) <= width]  # fmt: skip
        head = (fits[0] if fits else "◉ IN ZONE", "bold reverse green")
    elif view.state in ALERT_STATES:
        head = (f"✖ {view.state}", "bold reverse red")
    elif view.state == "WAITING":
        head = ("… waiting for the hub", "dim")
    else:
        head = (f"○ {view.state}", "bold")
    if not view.usable and view.dx_m is None:
        return ConeWords(label, value, head, [("no position", "bold")])
    if not view.usable:  # an old offset in the crew's words would be read as now
        age = f"newest {view.age_s:.0f} s old" if view.age_s is not None else "no fresh value"
        return ConeWords(label, value, head, [("no fresh position", "bold"), (age, "dim")])
    dx, dy, dz = view.dx_m or 0.0, view.dy_m or 0.0, view.dz_m or 0.0
    side, fore = words(dx, dy)
    dim = ""
    if compact or width < 34:
        lines = [(_fit(side, width), dim or "bold"), (_fit(fore, width), dim or "bold")]
        return ConeWords(label, value, head, lines)
    s = view.sigma_m or (math.nan,) * 3
    sources = (
        "from cones " + (", ".join(view.cameras) or "-")
        if view.state == QUALITY_WORDS["derived"]
        else "cameras " + (" ".join(view.cameras) or "-")
    )
    lines = [
        (f"{side}, {fore}", dim or "bold"),
        (f"dx {dx:+.3f}  dy {dy:+.3f} m", dim),
        (f"dz {dz:+.3f} m  travel {_num(view.travel_m, '+.2f')} m", dim),
        (f"±  {_num(s[0] * 1000, '.0f')} / {_num(s[1] * 1000, '.0f')} / "
         f"{_num(s[2] * 1000, '.0f')} mm (1σ)", "dim"),
        (sources + (f"  rejected {' '.join(view.rejected)}" if view.rejected else ""), "dim"),
    ]  # fmt: skip
    return ConeWords(label, value, head, lines)


def scale_words(scale_m: float) -> str:
    """Under the bullseye: its half-width."""
    return f"bullseye ±{scale_m:g} m"


# ---------------------------------------------------------------- the status line


@dataclass(frozen=True)
class Status:
    text: str
    silent: bool  # the hub has said nothing for HUB_SILENT_S: the line turns into an alarm


def status(state: LiveState, now_s: float, hub: str) -> Status:
    """The top line: the clock first (it is never cut off), then the session, recording and its
    duration, the store's size, heading and tilt; or that the hub is not responding."""
    clock = _clock(now_s)
    if state.hub_silent(now_s):
        since = (
            "never heard"
            if state.last_message_s is None
            else f"silent {now_s - state.last_message_s:.0f} s"
        )
        return Status(f" {clock}  ✖ HUB NOT RESPONDING ({since}): reconnecting to {hub}", True)
    s = state.session.body if state.session else {}
    hdg, tilt = heading(state, now_s)
    parts = [f" {clock}"]
    if s:
        rec = "● REC" if s.get("recording") else "○ not recording"
        started = s.get("started_s")
        dur = ""
        if isinstance(started, int | float):
            d = max(0, int(now_s - started - state.clock_offset_s()))
            dur = f" {d // 3600:d}:{d % 3600 // 60:02d}:{d % 60:02d}"
        size = s.get("store_bytes", -1)
        parts.append(f"session {s.get('session')} {rec}{dur}")
        parts.append(f"{size / 1e6:.1f} MB" if size >= 0 else "store ?")
    parts.append(f"heading {hdg:+.2f}°" if hdg is not None else "heading -")
    if tilt is not None:
        parts.append(f"tilt {tilt[0]:+.2f}/{tilt[1]:+.2f}°")
    return Status("  ".join(parts), False)


# ---------------------------------------------------------------- the set-down window

WINDOW_STALE_S = 5.0  # the hub says the window once a second: older than this is no answer
SPARKS = "▁▂▃▄▅▆▇█"
STRIP_SEPARATOR = "  │ "  # between the window's words and the heave strips


def _finite(v) -> bool:
    """A number to draw (a hub's message is checked for its keys, not each value)."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def spark(values: list[float | None], lo: float, hi: float, width: int) -> str:
    """A strip of `width` block characters from values (evenly sampled), on one scale lo..hi;
    an unknown value is a space."""
    if not values or width <= 0:
        return ""
    n = len(values)
    picks = [values[min(n - 1, round(i * (n - 1) / max(width - 1, 1)))] for i in range(width)]
    span = hi - lo
    out = []
    for v in picks:
        if not _finite(v):
            out.append(" ")
        elif span <= 1e-9:
            out.append(SPARKS[0])
        else:
            out.append(SPARKS[min(len(SPARKS) - 1, int((v - lo) / span * len(SPARKS)))])
    return "".join(out)


def _late_cone(state: LiveState, body: dict, now_s: float) -> bool:
    """Whether a cone the hub monitors (else any cone heard from) is STALE on this console."""
    names = body.get("monitored")
    names = names if isinstance(names, list) else list(state.cones)
    for name in names:
        entry = state.cones.get(name) if isinstance(name, str) else None
        if entry is None or state.age_s(float(entry.body["t_s"]), now_s) > STALE_SHOWN_S:
            return True
    return False


def window_line(state: LiveState, now_s: float, width: int) -> Line:
    """The set-down line under the cones: the next window ("window in 7 s for 6 s", "WINDOW
    NOW, 6 s left", "no window in the next 20 s", or the motion still being learned), counted
    down on the console's clock between the hub's messages; then, where it fits, each monitored
    cone's predicted heave over the horizon on one scale."""
    entry = state.window
    if entry is None:
        return ("set-down window: no prediction from the hub yet", "dim")
    age = now_s - entry.received_s
    if age > WINDOW_STALE_S:
        return (f"set-down window: no prediction from the hub for {age:.0f} s", "bold")
    b = entry.body
    if (b.get("landed") or b.get("predicting")) and _late_cone(state, b, now_s):
        # the hub judged its cones' freshness when it spoke, up to a second ago; a cone panel
        # that reads STALE now must not sit under "every cone is in its bucket" or a window
        return ("set-down: window: no forecast now: a cone's data is late", "bold")
    hub_now = now_s - state.clock_offset_s()
    w = b.get("window")
    words, style = str(b.get("words", "")), ""
    if (
        b.get("predicting")
        and not b.get("landed")
        and isinstance(w, dict)
        and _finite(w.get("start_s"))
    ):  # landed: the hub's words (the demo's landed topside read "WINDOW NOW, 19 s left")
        start, end = float(w["start_s"]), float(w["end_s"]) if _finite(w.get("end_s")) else 0.0
        more = " or more" if w.get("open") else ""
        if start <= hub_now < end:
            words, style = f"WINDOW NOW, {end - hub_now:.0f} s{more} left", "bold reverse"
        elif hub_now < start:
            words = f"window in {start - hub_now:.0f} s for {end - start:.0f} s{more}"
    text = f"set-down: {words}"
    # landed: no strip (beside "every cone is in its bucket" the demo drew a landing's
    # forecast, "heave next 20 s (1.16 m)", the lowering carried on as a wave)
    cones = b.get("cones") if isinstance(b.get("cones"), dict) and not b.get("landed") else {}
    cones = {
        c: v for c, v in cones.items() if isinstance(v, dict) and isinstance(v.get("dz_m"), list)
    }
    room = width - len(text) - 4
    if cones and room > 0:
        every = [v for c in cones.values() for v in c["dz_m"] if _finite(v)]
        if every:
            lo, hi = min(every), max(every)
            head = f"heave next {float(b.get('horizon_s', 20)):.0f} s ({hi - lo:.2f} m):"
            per = (room + 1 - len(head)) // max(len(cones), 1) - 4  # "A " strip "  " each
            if per >= 5:
                strips = "  ".join(
                    f"{c} {spark(cones[c].get('dz_m') or [], lo, hi, min(per, 21))}"
                    for c in sorted(cones)
                )
                text = f"{text}{STRIP_SEPARATOR}{head} {strips}"
    return (text, style)


# ---------------------------------------------------------------- camera health

HEALTH_COLUMNS_COMPACT = ("camera", "state", "fps", "lat ms", "age s", "markers", "px", "reproj",
                          "±mm", "flight")  # fmt: skip
HEALTH_COLUMNS_FULL = ("camera", "source", "state", "fps", "lat ms", "age s", "markers", "px min",
                       "reproj", "±mm", "flight", "drops", "last error")  # fmt: skip


@dataclass(frozen=True)
class HealthRow:
    camera: str
    cells: dict[str, str]  # column -> text
    live: bool  # False: the state cell stands out (in words as well)


def flight(timer: dict | None, drone: bool, hub_now_s: float) -> str:
    """A drone's flight time left, mm:ss, counted on from the hub's last word; '-' for a fixed
    camera, 'ground' for a drone not on station."""
    if not drone:
        return "-"
    if not timer:
        return "ground"
    left_s = float(timer["flight_min"]) * 60.0 - (hub_now_s - float(timer["on_station_s"]))
    mark = (
        " LAND"
        if left_s < 600
        else (" RELV" if hub_now_s >= timer.get("relief_at_s", 1e18) else "")
    )
    left_s = max(0.0, left_s)
    return f"{int(left_s // 60):02d}:{int(left_s % 60):02d}{mark}"


def health_columns(compact: bool) -> tuple[str, ...]:
    return HEALTH_COLUMNS_COMPACT if compact else HEALTH_COLUMNS_FULL


def camera_state(entry, age_s: float | None, now_s: float) -> str:
    """A camera's state in words: `live`, else in capitals (STALE when its heartbeats stopped
    or its newest frame is old, LOST when the hub says so)."""
    h = entry.body
    st = str(h.get("state", "?"))
    if now_s - entry.received_s > HEALTH_STALE_S or (age_s is not None and age_s > STALE_SHOWN_S):
        st = "STALE" if st == "live" else st.upper()
    if h.get("lost"):
        st = "LOST"
    return st if st == "live" else st.upper()


def health_rows(state: LiveState, now_s: float) -> list[HealthRow]:
    """One row per camera, by name, with every column of the full table."""
    offset = state.clock_offset_s()
    session = state.session.body if state.session else {}
    drones = session.get("drones") or {}
    is_drone = session.get("drone_flight_min") or {}
    rows = []
    for name in sorted(state.health):
        e = state.health[name]
        h = e.body
        last_frame, sent = h.get("last_frame_s"), h.get("t_s")
        # the newest frame's age when the heartbeat left the worker, plus the heartbeat's
        # own age: what the hub knew of this camera, and how long ago
        age = (
            now_s - offset - last_frame
            if isinstance(last_frame, int | float) and now_s - e.received_s > HEALTH_STALE_S
            else (sent - last_frame if isinstance(last_frame, int | float) else None)
        )
        st = camera_state(e, age, now_s)
        seen = len(h.get("markers_seen") or [])
        expected = len(h.get("markers_expected") or [])
        px = [float(v) for v in (h.get("marker_px") or {}).values()]
        cells = {
            "camera": name,
            "source": _short(str(h.get("source", ""))),
            "state": st,
            "fps": _num(h.get("fps"), ".1f"),
            "lat ms": _num(h.get("latency_ms"), ".0f"),
            "age s": _num(age, ".1f"),
            "markers": f"{seen}/{expected}" + ("" if seen >= expected else " !"),
            "px": _num(min(px) if px else None, ".0f"),
            "px min": _num(min(px) if px else None, ".0f"),
            "reproj": _num(h.get("reproj_px"), ".2f"),
            "±mm": _num(h.get("sigma_mm"), ".0f"),
            "drops": str(h.get("dropped", "-")),
            "flight": flight(drones.get(name), name in is_drone, now_s - offset),
            "last error": str(h.get("last_error") or "")[:60],
        }
        rows.append(HealthRow(name, cells, st == "live"))
    return rows


# ---------------------------------------------------------------- alarms


def _shelved(body: dict, hub_now_s: float) -> bool:
    return (body.get("shelved_until_s") or 0) > hub_now_s


def shown_alarms(state: LiveState, now_s: float) -> tuple[list[dict], int]:
    """The alarms in the order the pane shows them (active before cleared, by priority, the
    latest raise first), and how many are shelved (only counted). The keys act on this order."""
    hub_now = now_s - state.clock_offset_s()
    bodies = [e.body for e in state.alarms.values()]
    rows = sorted(
        (b for b in bodies if not _shelved(b, hub_now)),
        key=lambda b: (
            b.get("state") == "cleared",
            int(b.get("priority", 9)),
            -float(b.get("raised_s", 0)),
        ),
    )
    return rows, len(bodies) - len(rows)


def alarm_line(b: dict, hub_now_s: float) -> str:
    """One alarm: acknowledged or not, priority, its latest raise; cleared, or held ("clearing
    in N s": its condition gone, the text is as it last held), before the text so that a
    narrow screen never cuts it off; the text; raised again ("3×, first 12:00:01")."""
    mark = "  ack " if b.get("acked") else "*UNACK"
    prio = PRIORITY_WORDS.get(int(b.get("priority", 3)), "?")
    status = ""
    if b.get("state") == "cleared":
        status = "cleared: "
    elif isinstance(b.get("clears_at_s"), int | float):
        status = f"clearing in {max(0, math.ceil(b['clears_at_s'] - hub_now_s))} s, was: "
    raised = _clock(float(b.get("raised_s", hub_now_s)))
    line = f"{mark} {prio} {raised} {status}{b.get('text', '')}"
    if int(b.get("raises") or 1) > 1:
        first = float(b.get("first_raised_s") or b.get("raised_s", hub_now_s))
        line += f" ({b['raises']}×, first {_clock(first)})"
    return line


def alarm_lines(
    state: LiveState, now_s: float, compact: bool, room: int, cursor: str | None = None
) -> list[Line]:
    """The alarms pane, at most `room` lines, in shown_alarms' order: `*UNACK` until
    acknowledged, the cursor's alarm underlined; what to do under each on a wide screen; when
    more than fit, the last line counts them."""
    hub_now = now_s - state.clock_offset_s()
    rows, shelved = shown_alarms(state, now_s)
    if not rows:
        return [("alarms: none active" + (f" ({shelved} shelved)" if shelved else ""), "dim")]
    unacked = sum(1 for b in rows if not b.get("acked"))
    head = f"alarms: {len(rows)} active, {unacked} unacknowledged" + (
        f", {shelved} shelved" if shelved else ""
    )
    lines: list[Line] = []
    for b in rows:
        acked = bool(b.get("acked"))
        style = "" if acked else ("bold reverse red" if int(b.get("priority", 3)) == 1 else "bold")
        if cursor is not None and b.get("id") == cursor:
            style = f"{style} underline".strip()
        lines.append((alarm_line(b, hub_now), style))
        if not compact and not acked and b.get("action"):
            lines.append((f"        → {b['action']}", "italic"))
    room = max(1, room)
    if len(lines) > room:
        lines = [*lines[: room - 1], (f"… {head}", "dim")]
    return lines


def top_alarm(
    state: LiveState, unacked_only: bool, now_s: float | None = None, cursor: str | None = None
) -> dict | None:
    """The alarm a single key acts on: the one the cursor is on, else the first shown
    (unacknowledged, with unacked_only): the line the operator reads is the one acted on."""
    rows, _ = shown_alarms(state, time.time() if now_s is None else now_s)
    chosen = [b for b in rows if cursor is not None and b.get("id") == cursor]
    if chosen:
        return chosen[0]
    rows = [b for b in rows if not (unacked_only and b.get("acked"))]
    return rows[0] if rows else None


# ---------------------------------------------------------------- the camera view

SNAP_STALE_S = 2.5  # workers send a snapshot a second


def camera_caption(state: LiveState, camera: str | None, now_s: float) -> str:
    """The line over the camera view: which camera, which frame, how old."""
    if camera is None:
        return "camera: none yet"
    snap = state.snaps.get(camera)
    if snap is None:
        return f"{camera}: no snapshot yet"
    b = snap.body
    age = state.age_s(float(b.get("t_s", 0.0)), now_s)
    stale = "  STALE" if age > SNAP_STALE_S else ""
    return f"{camera}  frame {b.get('frame')}  {age:.1f} s old{stale}"


def cones_line(views: list[tuple[str, ConeView]], width: int) -> list[Line]:
    """Over the full-width camera view, every cone in a line: its name, its state (IN ZONE, LOST,
    STALE as the panels say them) and its clearance, so the picture hides no cone going wrong."""
    each = max(6, (width - max(0, len(views) - 1)) // max(1, len(views)))
    out: list[Line] = []
    for k, (name, view) in enumerate(views):
        _, value = clearance_words(view)
        room = each - len(name) - 1 - (len(value) + 3 if value else 0)  # the number first
        head, style = cone_words(view, True, max(room, 0)).head
        bare = head.split(" ", 1)[-1] if head[:1] in "◉✖○…" else head
        tries = [f" {head} {value} m", f" {head} {value}", f" {bare} {value}"] if value else []
        said = next((t for t in [*tries, f" {head}", f" {bare}"] if len(name + t) <= each), None)
        said = said if said is not None else f" {bare}"[: max(0, each - len(name))]
        if k:
            out.append(("│", "dim"))
        out.append((name, "bold"))
        out.append((said.ljust(each - len(name)), style))
    return out


# ---------------------------------------------------------------- the keys


def key_rows(bindings) -> list[tuple[str, str]]:
    """(keys, what they do) for each action, keys of one action together, in binding order;
    a binding's tooltip is its long description."""
    rows: dict[str, tuple[list[str], str]] = {}
    for b in bindings:
        keys, _ = rows.setdefault(b.action, ([], b.tooltip or b.description))
        keys.append(b.key_display or b.key)
    return [(", ".join(keys), what) for keys, what in rows.values()]
