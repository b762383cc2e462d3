"""bench.chains: every chain variant of one trained model, side by side."""

from __future__ import annotations

import json

from diffreg_plugin.bench.runners import chains


def test_variants_cover_every_chain_steps_and_a_warm_start():
    labels = [label for label, _, _ in chains.variants()]
    assert len(labels) == len(chains.CHAINS) * (len(chains.STEPS) + 1) == len(set(labels))
    warm = [kw for label, _, kw in chains.variants(200) if "warm" in label]
    assert all(kw["init"] == "prior" and kw["start_t"] == 200 for kw in warm)


def test_3d_variants_on_the_shipped_weights(tmp_path, capsys):
    assert chains.main(["rigid3d", "--test-pairs", "1", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "chains_rigid3d.json").read_text())
    for rows in result["sets"].values():
        assert len(rows) == len(chains.variants())
        one_step = {label: row["RR"] for label, row in rows.items() if label.endswith("steps=1")}
        assert len(set(one_step.values())) == 1  # one step: every chain is the same
        assert rows["soft/ddim steps=1"]["vs_soft_ddim_1"]["delta"] == 0.0
    assert "hard/fresh steps=4" in capsys.readouterr().out


def test_permutation_variants_run():
    result = chains.run_permutation(seeds=(0,), train_steps=3)
    assert set(result["rows"]) == {label for label, _, _ in chains.variants()}
    assert all(0.0 <= v[0] <= 1.0 for v in result["rows"].values())
    assert "permutation" in chains.format_table(result)
