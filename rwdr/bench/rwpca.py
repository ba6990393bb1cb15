"""Item 4: the rwPCA fit against scikit-learn's PCA."""

from __future__ import annotations

import numpy as np
import torch

from rwdr.bench.common import Section, median, side_by_side, table, yes_no
from rwdr.reducers import ReturnWeightedPCA


# --------------------------------------------------------------------------------- 4. rwPCA
def covariance_products(phi: torch.Tensor, repeats: int) -> dict[str, list[float]]:
    """Seconds of X^T X for the centred float64 pixels: torch's BLAS against numpy's."""
    from threadpoolctl import threadpool_limits

    centred = phi.double() - phi.double().mean(0)
    array = centred.numpy()
    with threadpool_limits(1):
        return side_by_side(
            {
                f"torch `X.T @ X` ({torch_blas()})": lambda: centred.T @ centred,
                f"numpy `X.T @ X` ({numpy_blas()})": lambda: array.T @ array,
            },
            repeats,
        )


def torch_blas() -> str:
    return "MKL" if torch.backends.mkl.is_available() else "torch's BLAS"


def numpy_blas() -> str:
    from threadpoolctl import threadpool_info

    apis = {info["internal_api"] for info in threadpool_info() if info["user_api"] == "blas"}
    return "OpenBLAS" if "openblas" in apis else "/".join(sorted(apis)) or "numpy's BLAS"


def item_rwpca(samples, weights: torch.Tensor, repeats: int) -> Section:
    from sklearn.decomposition import PCA as SklearnPCA
    from threadpoolctl import threadpool_limits

    phi = samples.get("observation")
    fitted = {}

    def ours():
        fitted["ours"] = ReturnWeightedPCA(n_features=phi.shape[1]).fit(phi, weights)

    def sklearn(solver):
        def fit():
            w = (weights / weights.mean()).numpy()
            # D Phi (the paper's Cov(D Phi)) in numpy, the baseline's own library: forming it
            # with torch's float32 -> float64 cast is slower here (rwdr.linalg.as_float64)
            rows = np.multiply(phi.numpy(), w[:, None])
            fitted[solver] = SklearnPCA(n_components=0.99, svd_solver=solver).fit(rows)

        return fit

    with threadpool_limits(1):
        times = side_by_side(
            {"ours": ours, "auto": sklearn("auto"), "covariance_eigh": sklearn("covariance_eigh")},
            repeats,
        )
    reducer = fitted["ours"]
    reference = fitted["covariance_eigh"]
    same_n = reducer.n_components == reference.n_components_
    ratio_gap = float(
        np.abs(reducer.explained_variance_ratio.numpy() - reference.explained_variance_ratio_).max()
    )
    rows = []
    for name, label in (
        ("auto", "`svd_solver='auto'`"),
        ("covariance_eigh", "`'covariance_eigh'`"),
    ):
        ratio = median(times["ours"]) / median(times[name])
        rows.append(
            [
                f"rwPCA fit vs scikit-learn PCA {label} of D Phi",
                f"{median(times['ours']):.3f} s",
                f"{median(times[name]):.3f} s",
                f"{ratio:.2f}",
                "<= 1",
                yes_no(ratio <= 1),
            ]
        )
    auto_solver = getattr(fitted["auto"], "_fit_svd_solver", "?")
    products = covariance_products(phi, repeats)
    body = [
        f"`ReturnWeightedPCA(explained_variance=0.99).fit(phi, d)` on the {phi.shape[0]:,} x "
        f"{phi.shape[1]} float32 pixels of a batch with the REPS weights d of item 3 (float64 "
        "inside) against `sklearn.decomposition.PCA(n_components=0.99)` on the weighted rows "
        "D Phi (the same eigenproblem; forming D Phi in float64 is inside its timing), one "
        f"BLAS thread, median of {repeats} fits. scikit-learn's `auto` chose "
        f"`{auto_solver}`. Same dimension: {same_n} ({reducer.n_components} vs "
        f"{reference.n_components_}); largest explained-variance-ratio gap {ratio_gap:.1e}.",
        "",
        *table(["item", "measured", "baseline", "ratio", "target", "met?"], rows),
        "",
        "Where the gap comes from: the fit is mostly the float64 product Phi_c^T Phi_c of the "
        "centred rows, and the two libraries' BLAS differ. The product alone, same matrix, one "
        f"thread, median of {repeats}:",
        "",
        *table(
            [f"X^T X, X = {phi.shape[0]:,} x {phi.shape[1]} float64", "s (median)"],
            [[name, f"{median(t):.3f}"] for name, t in products.items()],
        ),
    ]
    ratio = median(times["ours"]) / min(median(times["auto"]), median(times["covariance_eigh"]))
    return Section(
        "4. rwPCA fit vs scikit-learn's PCA",
        body,
        f"rwPCA {median(times['ours']):.3f} s vs scikit-learn {median(times['auto']):.3f} s (auto)"
        f" / {median(times['covariance_eigh']):.3f} s (covariance_eigh)",
        {"ratio": ratio},
    )
