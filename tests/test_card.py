"""The shipped model cards are what `controllers.training.card` writes from the weights alone.

Run where no training run folder exists (as in a fresh clone), so every number must come
from the weights' own metadata and the committed evaluation records.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from controllers.training import card

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "assets" / "models"


@pytest.mark.parametrize("student", [False, True])
def test_card_regenerates_from_the_weights_alone(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                 student: bool) -> None:
    monkeypatch.chdir(tmp_path)  # no runs/ or data/ here: nothing but the weights and the records
    out = tmp_path / "card.md"
    if student:
        argv = ["--student", "--model", str(MODELS / "convae_fast.pt"), "--results", str(REPO / "docs" / "fast" / "results")]
        shipped = MODELS / "convae_fast.md"
    else:
        argv = ["--model", str(MODELS / "convae.pt"), "--results", str(REPO / "docs" / "results")]
        shipped = MODELS / "README.md"
    assert card.main([*argv, "--out", str(out)]) == 0
    assert out.read_text() == shipped.read_text()


def test_card_names_each_stage_loss() -> None:
    """Stages 1-4 trained on the MSE, stages 5-6 on the peak-weighted loss: read from the file."""
    from controllers.convae.model import load_model

    stages = card.stages(load_model(MODELS / "convae.pt")[1])
    assert [s["loss"] for s in stages] == ["mse"] * 4 + ["peak"] * 2


def test_a_fine_tuned_student_keeps_its_whole_chain(tmp_path: Path) -> None:
    """A fine-tune of a distilled student records the distillation stages and the data sets it read,
    so its card can say how to redo every stage."""
    import json

    from controllers.training.train import data_set_records, parent_record

    distilled = {"minutes": 25.0, "distill_config": {"task_agents": [2, 12], "lr": 3e-4, "budget_minutes": 25},
                 "distilled_from": {"file": "convae.pt", "sha256": "ab"}, "init_from": {"distill_config": {}}}
    record = parent_record(tmp_path / "student.pt", distilled)
    assert record["distill_config"] == distilled["distill_config"] and record["distilled_from"]["file"] == "convae.pt"
    assert record["init_from"] == distilled["init_from"]
    (tmp_path / "big").mkdir()
    (tmp_path / "big" / "manifest.json").write_text(json.dumps(
        {"task_agents": [7, 12], "samples": 80, "seed": 9, "image_size": 256, "shard_size": 40, "method": "hybrid"}))
    rows = data_set_records([tmp_path / "big", tmp_path / "missing"])
    assert rows[0] == {"path": str(tmp_path / "big"), "samples": 80, "seed": 9, "task_agents": [7, 12],
                       "image_size": 256, "method": "hybrid"}
    assert rows[1] == {"path": str(tmp_path / "missing")}
    tuned = {"minutes": 35.0, "samples_seen": 1000, "init_from": record, "data_sets": rows[:1],
             "train_config": {"lr": 2e-4, "loss": "peak", "image_size": 256, "size_buckets": True,
                              "budget_minutes": 35.0, "peak_weight": 15.0, "long_chain_relays": 6,
                              "long_chain_factor": 4.0}}
    assert "7-12 task agents, seed 9" in card._student_stage(tuned)
    cmds = card._student_commands(tuned, 2)
    assert cmds[0].startswith("python -m controllers.training.dataset generate --task-agents 7-12 --samples 80 --seed 9")
    assert "--init runs/student-2/model.pt" in cmds[1] and "--long-chain-relays 6" in cmds[1]
    assert "controllers.training.distill" in card._student_commands(distilled, 0)[0]
