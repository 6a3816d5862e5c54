"""`main`'s MT50 rows: groups in difficulty order with their unweighted mean, and the published rows beside ours."""

from avavla.experiments.paper import PUBLISHED_MT50
from avavla.experiments.success import group_mean, groups_text, published_rows


def test_groups_print_in_difficulty_order_with_their_unweighted_mean():
    per_group = {"very_hard": 70.0, "hard": 61.7, "easy": 94.3, "medium": 66.4}
    text = groups_text(per_group)
    assert text == "easy 94, medium 66, hard 62, very hard 70; mean of groups 73.1"
    assert abs(group_mean(per_group) - (94.3 + 66.4 + 61.7 + 70.0) / 4) < 1e-9


def test_one_group_has_no_mean_of_groups():
    assert group_mean({"easy": 80.0}) is None
    assert groups_text({"easy": 80.0}) == "easy 80"


def test_published_rows_stand_beside_mt50_only():
    rows = published_rows("mt50")
    assert [r[1] for r in rows] == [f"published: {name}" for name, _ in PUBLISHED_MT50]
    assert rows[-1][4] == "mean of groups 85.8" and all(len(r) == 7 for r in rows)
    assert published_rows("mt10") == [] and published_rows("reach-v3") == []
