"""The alarm rules: what the hub can see going wrong, in the crew's words, with what to do.

Each function looks at one thing the hub knows (a camera's heartbeat, a cone's tracked state,
the recorder) and returns the conditions that hold now (console.alarms.Condition). The hub
evaluates them a few times a second and the AlarmBook raises and clears the alarms.
"""

from __future__ import annotations

import math

from console.alarms import HIGH, INFO, LOW, MEDIUM, Condition

MIN_RATE_HZ = 10.0  # thesis Table 2.1: at least 10 Hz
LOWER_WATCH_M = 1.0  # clearance under which a cone outside its tolerance means DO NOT LOWER
REPROJ_WARN_PX = 2.0  # a marker this far from its model: damaged, bent or dirty
CONE_LOST_S = 1.0  # a monitored cone with no position for this long
SKEW_WARN_S = 0.2  # a camera host's clock this far from the hub's spoils the fusion by time
RESTART_SHOWN_S = 60.0  # a worker restart stays an alarm this long (then it is in the events)
DISK_MIN_BYTES = 1 << 30  # under 1 GiB free, or under 5 % of the disk
DISK_MIN_FRACTION = 0.05
REFUSED_SHOWN_S = 60.0  # a refused worker key stays an alarm this long after its last try
HANDOVER_SHOWN_S = 60.0  # a drone hand-over and its gap stay an information alarm this long


def camera_conditions(
    camera: str, health: dict | None, lost: bool, silent_s: float | None, uptime_s: float
) -> list[Condition]:
    """A camera's heartbeat (as the hub forwards it); `lost` when none came for a while."""
    if health is None:
        if uptime_s > 10.0:
            return [
                Condition(
                    f"camera-silent.{camera}", HIGH, f"camera {camera}: no worker has reported",
                    f"start its worker (systemctl start topside-worker@{camera}) and check "
                    "its endpoint in the site file", camera,
                )
            ]  # fmt: skip
        return []
    if lost:
        return [
            Condition(
                f"camera-lost.{camera}", HIGH,
                f"camera {camera}: no heartbeat for {silent_s or 0:.0f} s",
                f"check the worker (systemctl status topside-worker@{camera}) and the link "
                "to its host", camera,
            )
        ]  # fmt: skip
    out: list[Condition] = []
    state = str(health.get("state", ""))
    if state in ("stalled", "reconnecting", "failed", "ended"):
        err = health.get("last_error") or "no frames"
        out.append(
            Condition(
                f"camera-stream.{camera}", HIGH, f"camera {camera}: stream {state} ({err})",
                "check the camera's cable or stream; the worker retries by itself", camera,
                on_delay_s=1.0,
            )
        )  # fmt: skip
        return out
    fps = health.get("fps")
    if state == "live" and isinstance(fps, int | float) and fps < MIN_RATE_HZ and uptime_s > 5:
        out.append(
            Condition(
                f"camera-rate.{camera}", MEDIUM,
                f"camera {camera}: measuring at {fps:.1f} Hz, under {MIN_RATE_HZ:.0f} Hz",
                "check the worker's CPU and the stream's frame rate", camera,
                on_delay_s=3.0, off_delay_s=3.0,
            )
        )  # fmt: skip
    size, calib = health.get("frame_size"), health.get("calib_size")
    if size and calib and list(size) != list(calib):
        out.append(
            Condition(
                f"camera-size.{camera}", HIGH,
                f"camera {camera}: frames are {size[0]}x{size[1]}, its calibration "
                f"{calib[0]}x{calib[1]}",
                "set the camera back to the calibrated resolution, or calibrate it again",
                camera,
            )
        )  # fmt: skip
    if state == "live":
        seen = set(health.get("markers_seen") or [])
        for marker in health.get("markers_expected") or []:
            if marker not in seen:
                out.append(
                    Condition(
                        f"marker-unseen.{camera}.{marker}", MEDIUM,
                        f"marker {marker} not seen by camera {camera}",
                        "check the view: occlusion, light, or the camera's aim", camera,
                        on_delay_s=1.0, off_delay_s=2.0,
                    )
                )  # fmt: skip
        reproj = health.get("reproj_px")
        if isinstance(reproj, int | float) and reproj > REPROJ_WARN_PX:
            out.append(
                Condition(
                    f"reproj.{camera}", LOW,
                    f"camera {camera}: reprojection error {reproj:.1f} px",
                    "a marker may be damaged, bent or dirty: compare the camera view", camera,
                    on_delay_s=3.0, off_delay_s=5.0,
                )
            )  # fmt: skip
    return out


def id_conditions(camera: str, unknown: set[int], duplicate: set[int]) -> list[Condition]:
    """Marker ids in view that the site does not know, or that were seen twice."""
    out = [
        Condition(
            f"marker-unknown.{camera}.{i}", MEDIUM,
            f"camera {camera}: unknown marker id {i} in view",
            "a wrong marker placed or configured: compare the site file with the camera view",
            camera, on_delay_s=1.0, off_delay_s=5.0,
        )
        for i in sorted(unknown)
    ]  # fmt: skip
    out += [
        Condition(
            f"marker-twice.{camera}.{i}", MEDIUM,
            f"camera {camera}: marker id {i} seen twice",
            "two markers carry one id: the measurement of that pair cannot be trusted",
            camera, on_delay_s=1.0, off_delay_s=5.0,
        )
        for i in sorted(duplicate)
    ]  # fmt: skip
    return out


def cone_conditions(
    cone: str,
    state,  # console.cones.ConeState or None
    age_s: float | None,
    tolerance_m: float,
    uptime_s: float,
) -> list[Condition]:
    """A monitored cone: lost, degraded, disputed, too uncertain, or not to be lowered."""
    if state is None or age_s is None or age_s > CONE_LOST_S:
        if uptime_s < 5.0:
            return []
        return [
            Condition(
                f"cone-lost.{cone}", HIGH, f"no position for cone {cone}: go visual",
                "both pairs lost: use the camera view and the crew's eyes", cone,
                off_delay_s=1.0,
            )
        ]  # fmt: skip
    out: list[Condition] = []
    if state.quality == "single":
        out.append(
            Condition(
                f"cone-degraded.{cone}", MEDIUM, f"cone {cone}: one pair lost (degraded)",
                "the other pair still measures; check the lost camera", cone,
                on_delay_s=1.0, off_delay_s=2.0,
            )
        )  # fmt: skip
    if state.quality == "disputed":
        out.append(
            Condition(
                f"cone-disputed.{cone}", HIGH,
                f"cone {cone}: cameras disagree beyond their uncertainty",
                "compare the camera views; a marker may have moved", cone,
                on_delay_s=0.5, off_delay_s=2.0,
            )
        )  # fmt: skip
    sigma = max(float(s) for s in state.sigma_m[:2])
    if math.isfinite(sigma) and sigma > tolerance_m:
        out.append(
            Condition(
                f"cone-accuracy.{cone}", MEDIUM,
                f"cone {cone}: uncertainty {sigma * 1000:.0f} mm, worse than the "
                f"{tolerance_m * 1000:.0f} mm tolerance",
                "do not rely on the number alone; check the camera views", cone,
                on_delay_s=2.0, off_delay_s=3.0,
            )
        )  # fmt: skip
    dx, dy = float(state.offset_m[0]), float(state.offset_m[1])
    horizontal = math.hypot(dx, dy)
    if state.clearance_m < LOWER_WATCH_M and horizontal > tolerance_m and not state.entered:
        side = f"{abs(dx):.2f} m to {'port' if dx >= 0 else 'starboard'}"
        fore = f"{abs(dy):.2f} m {'astern' if dy >= 0 else 'ahead'}"
        out.append(
            Condition(
                f"do-not-lower.{cone}", HIGH,
                f"DO NOT LOWER: cone {cone} {side}, {fore}",
                f"stop lowering; bring cone {cone} within {tolerance_m * 100:.0f} cm first",
                cone, off_delay_s=1.0,
            )
        )  # fmt: skip
    return out


def system_conditions(store_error: str | None, rows_dropped: int) -> list[Condition]:
    out = []
    if store_error:
        out.append(
            Condition(
                "store-write", HIGH, f"recording: {store_error}",
                "free disk space or release the store; rows are held in memory meanwhile",
                "hub", off_delay_s=2.0,
            )
        )  # fmt: skip
    if rows_dropped:
        out.append(
            Condition(
                "store-dropped", HIGH, f"recording: {rows_dropped} raw rows dropped",
                "the store could not be written for too long; see the events", "hub",
            )
        )  # fmt: skip
    return out


def host_conditions(
    camera: str, skew_s: float | None, restarted_s: float | None, now_s: float
) -> list[Condition]:
    """The camera's host: its clock against the hub's, and a worker that started again."""
    out = []
    if skew_s is not None and abs(skew_s) > SKEW_WARN_S:
        out.append(
            Condition(
                f"clock-skew.{camera}", MEDIUM,
                f"camera {camera}: its host's clock is {skew_s:+.2f} s from the hub's",
                "synchronise the clocks (chrony/PTP): the hub fuses cameras by capture time",
                camera, on_delay_s=5.0, off_delay_s=10.0,
            )
        )  # fmt: skip
    if restarted_s is not None and now_s - restarted_s < RESTART_SHOWN_S:
        out.append(
            Condition(
                f"worker-restarted.{camera}", LOW,
                f"camera {camera}: its worker restarted",
                f"read its log (journalctl -u topside-worker@{camera}) for why", camera,
                off_delay_s=0.0,
            )
        )  # fmt: skip
    return out


def disk_conditions(free_bytes: int | None, total_bytes: int | None, rate_bps: float) -> list:
    if free_bytes is None or not total_bytes:
        return []
    if free_bytes >= DISK_MIN_BYTES and free_bytes >= DISK_MIN_FRACTION * total_bytes:
        return []
    hours = free_bytes / rate_bps / 3600.0 if rate_bps > 0 else math.inf
    left = f", about {hours:.1f} h of recording" if math.isfinite(hours) else ""
    return [
        Condition(
            "disk-low", HIGH, f"disk nearly full: {free_bytes / 1e6:.0f} MB left{left}",
            "free space on the store's disk now; the hub keeps rows in memory when it is full",
            "hub", off_delay_s=10.0,
        )
    ]  # fmt: skip


def heading_conditions(
    heading_deg: float | None, reach_m: float, tolerance_m: float, lowest_clearance_m: float
) -> list[Condition]:
    """The topside's heading near set-down: turned so far that its farthest cone (reach_m
    from the middle) would miss its bucket by more than the tolerance."""
    if heading_deg is None or not math.isfinite(heading_deg) or lowest_clearance_m >= LOWER_WATCH_M:
        return []
    allowed_deg = math.degrees(tolerance_m / max(reach_m, 1e-6))
    if abs(heading_deg) <= allowed_deg:
        return []
    return [
        Condition(
            "heading", HIGH,
            f"heading {heading_deg:+.2f}° beyond ±{allowed_deg:.2f}°: the corner cones miss",
            "turn the topside (crane slew / DP heading) before lowering further", "topside",
            on_delay_s=0.5, off_delay_s=1.0,
        )
    ]  # fmt: skip


def security_conditions(refused: dict[str, tuple[float, str]], now_s: float) -> list[Condition]:
    """Peers the hub's CURVE subscriber refused (who -> (when last, why)), recently."""
    recent = sorted(who for who, (t, _) in refused.items() if now_s - t <= REFUSED_SHOWN_S)
    if not recent:
        return []
    first = f"{recent[0]}: {refused[recent[0]][1]}"
    more = f" and {len(recent) - 1} more" if len(recent) > 1 else ""
    return [
        Condition(
            "key-refused", HIGH, f"refused a worker: {first}{more}",
            "something on the network tries to feed the hub: find it, or list its key "
            "(topside keys) if it is ours", "hub", off_delay_s=0.0,
        )
    ]  # fmt: skip


def handover_conditions(handovers, now_s: float) -> list[Condition]:
    """Drone relief: each pair handed from one camera to another in the last minute, with the
    gap in its measurements (information: the station goes on being measured)."""
    out = []
    for h in handovers:
        if now_s - float(h.get("received_s", -math.inf)) > HANDOVER_SHOWN_S:
            continue
        out.append(
            Condition(
                f"handover.{h['pair']}", INFO,
                f"pair {h['pair']} handed over from {h['from']} to {h['to']}: "
                f"gap {h['gap_s']:.2f} s",
                "none: the relieving camera measures the station (its own calibration)",
                h["to"], off_delay_s=0.0,
            )
        )  # fmt: skip
    return out
