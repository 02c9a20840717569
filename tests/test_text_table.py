"""The terminal tables of ``yoeo registry list`` and ``yoeo registry evaluate``."""

from yoeo_policies.text_table import text_table


def test_columns_are_padded_to_their_widest_cell_under_a_ruler():
    lines = text_table(["id", "score"], [["yoeo/hopper-medium-gen@r3", "26.3"], ["x", ""]])
    assert lines == [
        "id                         score",
        "-------------------------  -----",
        "yoeo/hopper-medium-gen@r3  26.3",
        "x",
    ]
