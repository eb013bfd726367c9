"""What a transferable run costs at each start hour, and the credit of the start decision.

A transferable load runs once a day for Delta_i contiguous hours at P_tr (2)-(4); its payment
and emission depend on nothing but the hour it starts and the prices and intensities of the
hours it runs. Taking those as given (a price-taker: one load barely moves its own DLMP), the
payment of every feasible start is known at the day's end, so the start decision gets an
advantage of its own (``start_advantages``): what the run cost against the mean over the
starts still open, instead of the whole rest of the day's return, in which the adjustable
load's noise drowns a one-shot decision (docs/design.md#advantages).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from load_agent.loads import LoadParams


def learned_starts(p_tr_mw: np.ndarray) -> np.ndarray:
    """[D, A] the hour each transferable run starts, from the hourly load (or o) [D, T, A]."""
    on = np.asarray(p_tr_mw) > 0
    if not on.any(axis=1).all():
        raise ValueError("p_tr_mw: a day where a transferable load never ran")
    return on.argmax(axis=1)


def run_totals(hourly: np.ndarray, loads: Sequence[LoadParams]) -> list[np.ndarray]:
    """Per load, [D, S] P_tr x the sum of ``hourly`` [D, T, A] (a DLMP: the run's payment in $;
    a carbon intensity: its emission in t) over the run of every feasible start 0..T - Delta."""
    x = np.asarray(hourly, dtype=float)
    horizon = x.shape[1]
    out = []
    for a, load in enumerate(loads):
        window = np.lib.stride_tricks.sliding_window_view(x[:, :, a], load.delta_h, axis=1)
        out.append(load.p_tr_mw * window.sum(-1)[:, : horizon - load.delta_h + 1])
    return out


def start_advantages(totals: Sequence[np.ndarray], starts: np.ndarray, horizon: int) -> np.ndarray:
    """[D, T, A] advantage of each free start decision o_t, in the units of ``totals``.

    ``totals`` (``run_totals``, per load [D, S]) is what a run starting at s costs; ``starts``
    [D, A] where each day's run did start. At every hour t where o was free (not started
    before t, and at least two starts left: t <= S - 2) the decision's outcome is the cost of
    the run that followed, total[s*], against the mean over the starts still open,
    mean_{s >= t} total[s] (what a uniform start from t on would cost on that day's prices):
    d = mean_{s >= t} total[s] - total[s*], positive when the run came out cheaper. The
    advantage is d less the mean of d over the other days free at the same hour (leave one
    out; 0 with one such day), which stands for what the policy's own starts gain on
    average. Neither baseline depends on the day's own actions, so the estimate stays
    unbiased. 0 where o was forced."""
    starts = np.asarray(starts)
    adv = np.zeros((starts.shape[0], horizon, len(totals)))
    for a, total in enumerate(totals):
        n_starts = total.shape[1]
        # suffix means: open_mean[:, t] = mean(total[:, t:])
        open_mean = np.cumsum(total[:, ::-1], axis=1)[:, ::-1] / np.arange(n_starts, 0, -1)
        outcome = total[np.arange(total.shape[0]), starts[:, a]]
        free = np.arange(n_starts - 1)[None, :] <= starts[:, a : a + 1]
        d = np.where(free, open_mean[:, :-1] - outcome[:, None], 0.0)
        n = free.sum(0)
        others = np.where(n > 1, (d.sum(0) - d) / np.maximum(n - 1, 1), 0.0)
        adv[:, : n_starts - 1, a] = np.where(free, d - others, 0.0)
    return adv
