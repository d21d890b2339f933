"""Recognise one recorded vehicle across scenario files, and keep each of its planning moments once.

NGSIM's CommonRoad files are crops of one recording. Files of one map id hold the same traffic in
the same coordinates; crops of different map ids share vehicles, shifted in space and in time.
Two tracks are taken for the same vehicle when

* they are identical: same size, same absolute time steps, same positions; or
* their moving stretches agree: 2 s windows of speed and per-step displacement (both unchanged by
  a shift of the crop), with equal sizes, agree at one time offset for at least half of the
  windows where both tracks are recorded and moving. Windows that cover less than 1 m are left
  out: two cars of one size standing still in a jam look alike.

Each vehicle then gets a common timeline (the offsets found). Its candidate frames are kept
greedily, from its longest track first, unless a kept frame of the same vehicle lies less than
0.5 s away on that timeline: copies of a moment, exact or phase-shifted by a few time steps, are
dropped, while stretches that only one crop recorded still give frames.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from gptdriver.sources.commonroad.reader import RecordedScenario

WINDOW_SECONDS = 2.0
MIN_WINDOW_TRAVEL_M = 1.0
MIN_AGREEMENT = 0.5
# Features are compared as integers of 0.1 mm (and 0.1 mm/s): the precision CommonRoad files store
# (4 decimals). Coarser rounding would let float noise from the crops' shifted coordinates push
# values across a rounding edge (1 cm edges did so for a third of the windows).
_PER_METRE = 10_000.0
_MAX_BUCKET = 64  # a window shared by more tracks than this is too generic to identify anything

Track = tuple[int, int]  # (scenario index, row)


@dataclass(frozen=True)
class VehicleMatches:
    """Which physical vehicle each track is, and where its columns lie on that vehicle's timeline.

    vehicle[s]: (M_s,) physical vehicle index of each row of scenario s.
    time_base[s]: (M_s,) common-timeline step of column 0 of scenario s, for each row.
    """

    vehicle: list[np.ndarray]
    time_base: list[np.ndarray]
    n_vehicles: int


def _extent(present: np.ndarray) -> tuple[int, int]:
    """First and last recorded column of a track."""
    columns = np.flatnonzero(present)
    return int(columns[0]), int(columns[-1])


def _size_key(scenario: RecordedScenario, row: int) -> tuple:
    return (
        round(scenario.dt * 1000),
        round(scenario.lengths[row] * _PER_METRE),
        round(scenario.widths[row] * _PER_METRE),
    )


def _moving_windows(scenario: RecordedScenario, row: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Window features of one track: (K, width * 3) int64 rows and their start columns (K,).

    Window starting at column c covers speeds at c .. c+width-1 and the displacements into them.
    Only windows fully recorded and travelling at least MIN_WINDOW_TRAVEL_M are returned.
    """
    positions, speeds, present = scenario.positions[row], scenario.speeds[row], scenario.present[row]
    if len(present) < width + 1:
        return np.zeros((0, width * 3), np.int64), np.zeros(0, np.int64)
    steps = np.diff(positions, axis=0)  # (T-1, 2): step into column c+1
    known = present[1:] & present[:-1]
    features = np.column_stack([speeds[1:], steps])  # (T-1, 3)
    travel = np.hypot(steps[:, 0], steps[:, 1])
    window_known = np.lib.stride_tricks.sliding_window_view(known, width).all(axis=1)
    window_travel = np.convolve(np.where(known, travel, 0.0), np.ones(width), "valid")
    starts = np.flatnonzero(window_known & (window_travel >= MIN_WINDOW_TRAVEL_M))
    quantised = np.round(np.nan_to_num(features) * _PER_METRE).astype(np.int64)
    windows = np.lib.stride_tricks.sliding_window_view(quantised, (width, 3))[:, 0]  # (T-width, width, 3)
    return windows[starts].reshape(len(starts), width * 3), starts + 1


def match_vehicles(scenarios: Sequence[RecordedScenario]) -> VehicleMatches:
    """Group the tracks of all scenarios into physical vehicles (see the module docstring)."""
    tracks: list[Track] = [(s, r) for s, scenario in enumerate(scenarios) for r in range(len(scenario))]
    extents = {t: _extent(scenarios[t[0]].present[t[1]]) for t in tracks}
    links: dict[Track, list[tuple[Track, int]]] = defaultdict(list)  # (other, offset): base_other = base + offset

    def link(a: Track, b: Track, offset: int) -> None:
        links[a].append((b, offset))
        links[b].append((a, -offset))

    # Identical tracks: same absolute steps, same positions.
    identical: dict[tuple, list[Track]] = defaultdict(list)
    for s, r in tracks:
        scenario = scenarios[s]
        start, end = extents[(s, r)]
        key = (
            _size_key(scenario, r),
            scenario.first_step + start,
            np.round(scenario.positions[r, start : end + 1] * _PER_METRE).astype(np.int64).tobytes(),
        )
        identical[key].append((s, r))
    for group in identical.values():
        for a, b in zip(group, group[1:]):
            link(a, b, extents[a][0] - extents[b][0])

    # Shifted copies: vote for time offsets through shared moving windows.
    window_starts: dict[Track, np.ndarray] = {}
    buckets: dict[tuple, list[tuple[Track, int]]] = defaultdict(list)
    for s, r in tracks:
        scenario = scenarios[s]
        width = max(1, round(WINDOW_SECONDS / scenario.dt))
        rows, starts = _moving_windows(scenario, r, width)
        window_starts[(s, r)] = starts
        size = _size_key(scenario, r)
        for features, start in zip(rows, starts):
            buckets[(size, features.tobytes())].append(((s, r), int(start)))
    votes: Counter = Counter()
    for entries in buckets.values():
        if len({track for track, _ in entries}) > _MAX_BUCKET:
            continue
        for (a, ca), (b, cb) in combinations(entries, 2):
            if a == b:
                continue
            if a > b:
                a, ca, b, cb = b, cb, a, ca
            votes[(a, b, ca - cb)] += 1
    best: dict[tuple[Track, Track], tuple[int, int]] = {}
    for (a, b, offset), count in votes.items():
        if count > best.get((a, b), (0, 0))[1]:
            best[(a, b)] = (offset, count)
    for (a, b), (offset, count) in sorted(best.items()):
        # Column ca of a shows the moment of column ca - offset of b.
        low = max(extents[a][0], extents[b][0] + offset)
        high = min(extents[a][1], extents[b][1] + offset)
        width = max(1, round(WINDOW_SECONDS / scenarios[a[0]].dt))
        in_a = window_starts[a]
        in_b = window_starts[b] + offset
        shared = min(
            int(np.sum((in_a >= low) & (in_a + width - 1 <= high))),
            int(np.sum((in_b >= low) & (in_b + width - 1 <= high))),
        )
        if shared and count >= MIN_AGREEMENT * shared:
            link(a, b, offset)

    vehicle = [np.full(len(s), -1, dtype=np.int64) for s in scenarios]
    time_base = [np.zeros(len(s), dtype=np.int64) for s in scenarios]
    n_vehicles = 0
    for root in tracks:
        if vehicle[root[0]][root[1]] >= 0:
            continue
        vehicle[root[0]][root[1]] = n_vehicles
        time_base[root[0]][root[1]] = scenarios[root[0]].first_step
        stack = [root]
        while stack:
            a = stack.pop()
            for b, offset in links[a]:
                if vehicle[b[0]][b[1]] < 0:
                    vehicle[b[0]][b[1]] = n_vehicles
                    # base_b + cb = base_a + ca with ca - cb = offset.
                    time_base[b[0]][b[1]] = time_base[a[0]][a[1]] + offset
                    stack.append(b)
        n_vehicles += 1
    return VehicleMatches(vehicle=vehicle, time_base=time_base, n_vehicles=n_vehicles)


def select_frames(
    candidates: dict[Track, np.ndarray], matches: VehicleMatches, min_gap_steps: dict[int, int]
) -> list[tuple[int, int, int]]:
    """Keep each vehicle's moments once: (scenario, row, column) triples, in scenario and row order.

    candidates: (scenario, row) -> columns where that track can be the ego.
    min_gap_steps: scenario -> time steps per 0.5 s; kept frames of one vehicle are at least that far apart.
    """
    by_vehicle: dict[int, list[Track]] = defaultdict(list)
    for track, columns in candidates.items():
        if len(columns):
            by_vehicle[int(matches.vehicle[track[0]][track[1]])].append(track)
    kept: list[tuple[int, int, int]] = []
    for vehicle_tracks in by_vehicle.values():
        vehicle_tracks.sort(key=lambda t: (-len(candidates[t]), t))
        taken: list[int] = []
        for s, r in vehicle_tracks:
            base, gap = int(matches.time_base[s][r]), min_gap_steps[s]
            for column in candidates[(s, r)]:
                step = base + int(column)
                if all(abs(step - other) >= gap for other in taken):
                    taken.append(step)
                    kept.append((s, r, int(column)))
    return sorted(kept)
