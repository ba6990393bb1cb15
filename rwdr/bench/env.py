"""Item 5: batched pixelworld against Gymnasium's SyncVectorEnv."""

from __future__ import annotations

from rwdr.bench.common import Section, Sizes, table, yes_no


# ------------------------------------------------------------------------- 5. batched env
def item_env(sizes: Sizes, repeats: int) -> Section:
    from rwdr.envs.bench import gymnasium_rate, torchrl_rate

    rows, ratios = [], {}
    for batch in sizes.env_batches:
        ours = torchrl_rate(batch, sizes.env_seconds, repeats)
        theirs = gymnasium_rate(batch, sizes.env_seconds, repeats)
        ratios[batch] = ours / theirs
        target = ">= 20x" if batch == max(sizes.env_batches) else "-"
        met = yes_no(ours / theirs >= 20) if batch == max(sizes.env_batches) else ""
        rows.append(
            [
                f"B = {batch}: PixelWorldEnv (TorchRL) vs SyncVectorEnv (Gymnasium), steps/s",
                f"{ours:,.0f}",
                f"{theirs:,.0f}",
                f"{ours / theirs:.1f}x",
                target,
                met,
            ]
        )
    body = [
        "Random in-box actions, finished rows reset, a step is one env transition (a vector "
        f"step of B envs counts B); median of {repeats} windows of {sizes.env_seconds:g} s per "
        "cell (`rwdr.envs.bench`, also `make bench-env`).",
        "",
        *table(["item", "measured", "baseline", "ratio", "target", "met?"], rows),
    ]
    largest = max(sizes.env_batches)
    return Section(
        "5. Batched pixelworld vs Gymnasium's SyncVectorEnv",
        body,
        ", ".join(f"B={b}: {r:.1f}x" for b, r in ratios.items()),
        {"ratio": ratios[largest]},
    )
