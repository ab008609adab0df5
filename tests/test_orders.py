"""Order-data loader: the §2.3 statistics, the first-appearance orders, every error case, the generator."""

from __future__ import annotations

from pathlib import Path

import pytest

from aope_sim_node.sim.orders import OrderDataError, OrderSet, load_orders


def test_authors_statistics(lm: OrderSet, hm: OrderSet) -> None:
    assert (lm.n_orders, lm.n_items, lm.n_type, lm.n_ship) == (179, 201, 16, 42)
    assert (hm.n_orders, hm.n_items, hm.n_type, hm.n_ship) == (186, 200, 95, 41)
    assert lm.ship_ids[:4] == ("B48T14", "B61T10", "B72T13", "B39T14")
    assert hm.ship_ids[:4] == ("B02T12", "B13T01", "B06T07", "B06T05")
    lm_map = dict(zip(lm.type_ids, lm.locations))
    assert [lm_map[t] for t in ("I0003", "I0002", "I0005", "I0006", "I0011")] == [0, 5, 3, 2, 3]
    assert (lm.t_ofs, hm.t_ofs) == (6.6, 6.4)
    assert lm.id()["sha256"] != hm.id()["sha256"] and len(lm.sha256) == 64


def test_user_files_round_trip(tmp_path: Path, lm: OrderSet) -> None:
    (tmp_path / "o.csv").write_text(lm.csv_text())
    (tmp_path / "l.txt").write_text(lm.locations_text().rstrip("\n"))  # no final newline, as the authors' files
    again = load_orders(str(tmp_path / "o.csv"), tmp_path / "l.txt", t_ofs=6.0)
    assert again.sha256 == lm.sha256 and again.need == lm.need and again.t_ofs == 6.0
    assert again.name == "o"


@pytest.mark.parametrize(
    ("csv", "locations", "message"),
    [
        ("product,orders,ship_id\nA,1,S\n", "0\n", "line 1: header must be 'product_id,orders,ship_id'"),
        ("product_id,orders,ship_id\nA,x,S\n", "0\n", "line 2: orders must be a positive integer, got 'x'"),
        ("product_id,orders,ship_id\nA,0,S\n", "0\n", "line 2: orders must be a positive integer, got '0'"),
        ("product_id,orders,ship_id\nA,-3,S\n", "0\n", "line 2: orders must be a positive integer, got '-3'"),
        ("product_id,orders,ship_id\nA,1,S\nA,2,S\n", "0\n", "line 3: duplicate order line for shipment 'S'"),
        ("product_id,orders,ship_id\nA,1,S\nB,1,S\n", "0\n", "1 storage locations for 2 item types"),
        ("product_id,orders,ship_id\nA,1,S\n", "6\n", "line 1: storage location must be 0..5, got 6"),
        ("product_id,orders,ship_id\nA,1,S\n", "\nfar\n", "line 2: storage location must be an integer 0..5"),
        ("product_id,orders,ship_id\nA,1\n", "0\n", "line 2: expected 'product_id,orders,ship_id'"),
        ("product_id,orders,ship_id\n", "", "no order lines"),
    ],
)
def test_bad_files_name_file_line_and_problem(tmp_path: Path, csv: str, locations: str, message: str) -> None:
    (tmp_path / "o.csv").write_text(csv)
    (tmp_path / "l.txt").write_text(locations)
    with pytest.raises(OrderDataError) as raised:
        load_orders(str(tmp_path / "o.csv"), tmp_path / "l.txt")
    text = str(raised.value)
    assert message in text
    assert str(tmp_path) in text
    assert "\n" not in text


def test_missing_and_misused_arguments(tmp_path: Path) -> None:
    with pytest.raises(OrderDataError, match="needs --locations"):
        load_orders(str(tmp_path / "o.csv"))
    with pytest.raises(OrderDataError, match="order file not found"):
        load_orders(str(tmp_path / "o.csv"), tmp_path / "l.txt")
    with pytest.raises(OrderDataError, match="generated:low-mix:SEED"):
        load_orders("generated:mid-mix:1")
    with pytest.raises(OrderDataError, match="positive"):
        load_orders("LM", t_ofs=-1)


def test_order_dir_from_environment(tmp_path: Path, lm: OrderSet, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "LowMixedOrder.csv").write_text(lm.csv_text())
    (tmp_path / "ones_place_LM_rs2.csv").write_text(lm.locations_text())
    monkeypatch.setenv("AOPE_ORDER_DIR", str(tmp_path))
    assert load_orders("LM").sha256 == lm.sha256
    monkeypatch.setenv("AOPE_ORDER_DIR", str(tmp_path / "nowhere"))
    with pytest.raises(OrderDataError, match="AOPE_ORDER_DIR"):
        load_orders("LM")


@pytest.mark.parametrize(("mix", "counts", "lines"), [("low-mix", (179, 201, 16, 42), (2, 10)), ("high-mix", (186, 200, 95, 41), (1, 9))])
def test_generator_has_the_papers_counts(mix: str, counts: tuple[int, int, int, int], lines: tuple[int, int]) -> None:
    for seed in (1, 2, 3):
        orders = load_orders(f"generated:{mix}:{seed}")
        assert (orders.n_orders, orders.n_items, orders.n_type, orders.n_ship) == counts
        per_ship = [len(need) for need in orders.need]
        assert lines[0] <= min(per_ship) and max(per_ship) <= lines[1]
        assert set(orders.locations) <= set(range(6))
    assert load_orders(f"generated:{mix}:5").sha256 == load_orders(f"generated:{mix}:5").sha256
    assert load_orders(f"generated:{mix}:5").sha256 != load_orders(f"generated:{mix}:6").sha256
