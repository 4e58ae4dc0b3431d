"""The daily demand cycle, and repeating a short scenario over a long horizon with it.

`HOURLY` is the relative traffic volume of each clock hour of a weekday, shaped like urban
loop-detector profiles: quiet nights (03:00 is about 6 % of the daily mean), a morning peak at
08:00, a midday plateau, the evening peak at 17:00 and a slow decline to midnight. The grid city's
demand follows it, and `tile_minutes` uses it to scale a short real scenario to other times of day.
"""

from __future__ import annotations

import numpy as np

# relative traffic per clock hour 0..23 (roughly % of the daily total; normalised below)
_PERCENT = np.array([
    0.9, 0.6, 0.45, 0.4, 0.55, 1.4, 3.6, 6.6, 7.4, 5.8, 5.0, 5.2,
    5.5, 5.4, 5.4, 6.0, 7.0, 7.6, 6.6, 4.8, 3.5, 2.8, 2.2, 1.25,
])
HOURLY = _PERCENT / _PERCENT.mean()  # mean over the day = 1


def demand_factor(clock_s: np.ndarray | float) -> np.ndarray:
    """Relative demand at clock time(s) in seconds since a midnight (any day; periodic over 24 h).

    Piecewise linear between the hour midpoints, so a per-minute factor has no jumps at full hours.
    """
    h = (np.asarray(clock_s, dtype=np.float64) / 3600.0 - 0.5) % 24.0
    lo = np.floor(h).astype(np.int64) % 24
    frac = h - np.floor(h)
    return HOURLY[lo] * (1.0 - frac) + HOURLY[(lo + 1) % 24] * frac


def hour_factor(hour_index: int) -> float:
    """Mean relative demand of one whole clock hour (hour 0 = 00:00–01:00 of day 0)."""
    return float(HOURLY[hour_index % 24])


def parse_clock(text: str) -> int:
    """'HH:MM' → seconds after midnight."""
    try:
        hh, mm = text.split(":")
        h, m = int(hh), int(mm)
    except ValueError:
        raise ValueError(f"clock {text!r}: expected HH:MM, e.g. 08:00") from None
    if not (0 <= h < 24 and 0 <= m < 60):
        raise ValueError(f"clock {text!r}: hours must be 0..23 and minutes 0..59")
    return h * 3600 + m * 60


def tile_minutes(counts: np.ndarray, entries: np.ndarray, needed: int, clock0_s: float, seed: int
                 ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Repeat M simulated minutes over `needed` minutes with time-of-day scaling.

    Target minute j (clock time clock0 + 60 j) copies source minute m = j mod M, whose own clock
    time is clock0 + 60 m, scaled by f = demand_factor(clock_j) / demand_factor(clock_m): every
    count c becomes floor(f)·c + Binomial(c, f − floor(f)) (for f < 1 that is binomial thinning:
    each counted vehicle is kept with probability f). The first M minutes are the simulation
    itself (f = 1). Cells are thinned independently, and entries per minute the same way.
    Draws come from one generator seeded with `seed`, minute after minute: deterministic.
    """
    counts = np.asarray(counts)
    entries = np.asarray(entries)
    M = counts.shape[0]
    if M < 1:
        raise ValueError("nothing to tile: no simulated minutes")
    j = np.arange(needed)
    m = j % M
    f = demand_factor(clock0_s + 60.0 * j) / demand_factor(clock0_s + 60.0 * m)
    f[j < M] = 1.0
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7111E]))
    out = np.empty((needed,) + counts.shape[1:], dtype=np.int64)
    out_e = np.empty(needed, dtype=np.int64)
    for k in range(needed):
        src, e = counts[m[k]].astype(np.int64), int(entries[m[k]])
        if f[k] == 1.0:
            out[k], out_e[k] = src, e
            continue
        whole = np.floor(f[k])
        frac = f[k] - whole
        out[k] = int(whole) * src + rng.binomial(src, frac)
        out_e[k] = int(whole) * e + rng.binomial(e, frac)
    info = {
        "simulated_minutes": int(M),
        "tiled_minutes": int(needed),
        "repeats": round(needed / M, 3),
        "rule": "minute j copies simulated minute j mod M scaled by f = D(clock_j)/D(clock_(j mod M)) "
                "(daily profile D, dorl_runtime.env.traffic.daily.HOURLY): floor(f)·count + "
                "Binomial(count, frac(f)), seeded",
        "factor_min": round(float(f.min()), 4),
        "factor_max": round(float(f.max()), 4),
    }
    return out, out_e, info
