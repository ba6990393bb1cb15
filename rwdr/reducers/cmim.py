"""Greedy CMIM feature selection (Fleuret 2004), with Fleuret's lazy evaluation."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import torch
from torch import Tensor

from rwdr.reducers.information import (
    ConditionalInformationTable,
    marginal_information,
    mutual_information_from_counts,
)
from rwdr.reducers.sparse_information import (
    SPARSE_FRACTION_LIMIT,
    SparseCodes,
    SparseConditionalInformation,
    _ragged_arange,
)


@contextlib.contextmanager
def single_intra_op_thread():
    """Run torch ops on one thread, then restore the thread count.

    CMIM issues thousands of small, cache-resident ops: more OpenMP threads gain little on them
    and stall whenever a core is busy elsewhere (every parallel region waits for a descheduled
    thread), so one thread is the robust choice (docs/method.md, "Defaults").
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def cmim_select(
    codes: Tensor | SparseCodes,
    target: Tensor,
    k: int,
    bins: int,
    target_bins: int,
    candidates_per_round: int = 16,
    pairs_per_chunk: int = 32,
    sparse_limit: float = SPARSE_FRACTION_LIMIT,
) -> tuple[Tensor, Tensor]:
    """Greedy CMIM (Fleuret 2004): pick argmax_j min(I(X_j; Y), min_{s selected} I(X_j; Y|X_s)).

    Lazy evaluation as in Fleuret's fast CMIM: each column keeps a partial score (an upper
    bound, since a min only falls) and how many selected columns it has been scored against.
    Each step brings only the columns with the highest bounds up to date, a few at a time,
    until no remaining bound beats the best exact score. Exact ties at zero (columns that add
    nothing, constant ones included) are broken by the marginal information, then by index.

    The information comes from :class:`SparseConditionalInformation` when the codes are
    sparse (at most ``sparse_limit`` of the entries off their column's reference code, as
    pixels are), else from :class:`ConditionalInformationTable`; both give the same values
    bit for bit, so the choice only changes the speed.

    Args:
        codes: [m, N] discretised features in [0, bins), or their :class:`SparseCodes`.
        target: [N] discretised target in [0, target_bins).

    Returns:
        (selected column indices [k] in selection order, marginal information [m]).
    """
    sparse = codes
    if not isinstance(codes, SparseCodes):
        sparse = SparseCodes.from_codes(codes, bins, sparse_limit)
    target_numpy = target.cpu().numpy()
    if sparse is not None:
        information = SparseConditionalInformation(sparse, target_numpy, target_bins)
        marginal = mutual_information_from_counts(information.marginal_counts())
    else:
        table = ConditionalInformationTable(codes, target, bins, target_bins, pairs_per_chunk)
        marginal = marginal_information(codes, target, bins, target_bins)

        def information(columns, given):
            return table(torch.from_numpy(columns), torch.from_numpy(given)).numpy()

    return torch.from_numpy(
        _lazy_cmim(marginal.numpy(), k, information, candidates_per_round)
    ), marginal


def _lazy_cmim(marginal: np.ndarray, k: int, information, per_round: int) -> np.ndarray:
    n_columns = marginal.shape[0]
    scores = marginal.copy()
    scored_against = np.zeros(n_columns, dtype=np.int64)
    available = np.ones(n_columns, dtype=bool)
    selected = np.zeros(k, dtype=np.int64)
    for step in range(k):
        best = _lazy_cmim_step(
            scores, scored_against, available, selected[:step], information, per_round
        )
        if scores[best] <= 0.0:  # all remaining add nothing: prefer informative ones
            best = int(np.argmax(np.where(available, marginal, -1.0)))
        selected[step] = best
        available[best] = False
    return selected


def _lazy_cmim_step(scores, scored_against, available, selected, information, per_round):
    """Bring the top-bound columns up to date until the best exact score beats every bound."""
    # descending, ties in index order (negation is exact)
    order = np.argsort(-np.where(available, scores, -1.0), kind="stable")
    order = order[: int(available.sum())]
    best, best_score, position = int(order[0]), -math.inf, 0
    while position < order.shape[0] and scores[order[position]] > best_score:
        batch = order[position : position + per_round]
        batch = batch[scores[batch] > best_score]
        position += per_round
        _update_scores(scores, scored_against, batch, selected, information)
        top = int(batch[np.argmax(scores[batch])])
        if scores[top] > best_score:
            best, best_score = top, float(scores[top])
    return best


def _update_scores(scores, scored_against, columns, selected, information):
    """scores[c] = min(scores[c], I(X_c; Y | X_s)) for the selected s that c has not seen."""
    missing = selected.shape[0] - scored_against[columns]
    if missing.sum() > 0:
        pair_columns = np.repeat(columns, missing)
        pair_given = selected[_ragged_arange(scored_against[columns], missing)]
        values = information(pair_columns, pair_given)
        has_pairs = missing > 0
        first = np.cumsum(missing)[has_pairs] - missing[has_pairs]
        lowest = np.minimum.reduceat(values, first)
        touched = columns[has_pairs]
        scores[touched] = np.minimum(scores[touched], lowest)
    scored_against[columns] = selected.shape[0]
