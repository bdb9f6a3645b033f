"""The model card's Markdown: every table the evaluation report holds."""

from training.card import markdown


def test_closed_loop_tables_by_policy_and_scenario():
    row = {"episodes": 2, "collision_rate": 0.5, "offroad_rate": 0.0, "progress_m": 100.0, "mean_speed": 10.0}
    by = {"merge": {**row, "collision_rate": 1.0}, "racetrack": {**row, "offroad_rate": 1.0}}
    card = {
        "name": "m",
        "data": "logs",
        "commands": ["python -m training.collect"],
        "training_steps": {},
        "training_seconds": {},
        "evaluation": {"closed_loop": {p: {**row, "by_scenario": by} for p in ("model", "expert")}},
        "shortfalls": ["closed loop"],
    }
    text = markdown(card)
    assert "| model | 0.50 | 0.00 | 100 | 10.0 |" in text
    assert "| scenario | model | expert |" in text
    assert "| merge | 1.00 / 0.00 | 1.00 / 0.00 |" in text and "| racetrack | 0.50 / 1.00 | 0.50 / 1.00 |" in text
    assert text.rstrip().endswith("- closed loop")
