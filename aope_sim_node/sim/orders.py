"""Order data: the authors' CSV format, a validating loader and a generator of look-alike order sets.

An order set is the shipments (uniq_ship, first-appearance order), the item types (uniq_type, first-appearance
order), each shipment's order lines in file order, and each type's storage location 0..5 (AOPE_SPEC.md §2).
Every order set has an id — name, sha256 of its canonical content, n_ship, n_type, n_items — and the t_ofs of
its terminal reward (§15.2), so that nothing made with one order set is silently used with another.

Specs understood by `load_orders`:
  LM, HM                         the authors' data, found in $AOPE_ORDER_DIR, else ../shared/order_data
                                 relative to the repository root
  PATH.csv (+ locations=PATH)    any data in the authors' format
  generated:low-mix:SEED         a drawn order set with LM's exact counts (179 lines, 201 items, 16 types, 42 ships)
  generated:high-mix:SEED        the same with HM's counts (186 lines, 200 items, 95 types, 41 ships)
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aope_interfaces_py.cli import option

__all__ = [
    "DEFAULT_T_OFS",
    "KNOWN_T_OFS",
    "N_LOCATIONS",
    "OrderDataError",
    "OrderSet",
    "OrdersConfig",
    "default_order_dir",
    "load_orders",
]

N_LOCATIONS = 6
"""Storage locations per conveyor (index 0..5), §3."""

CSV_HEADER = "product_id,orders,ship_id"

KNOWN_T_OFS = {"LM": 6.6, "HM": 6.4, "generated:low-mix": 6.6, "generated:high-mix": 6.4}
"""t_ofs (ksec) of §15.2 for the authors' sets, and for generated sets by the set they imitate."""

DEFAULT_T_OFS = 6.6
"""t_ofs for user data when --t-ofs is not given: LM's value (rewards stay positive below 6600 s)."""

_AUTHORS_FILES = {
    "LM": ("LowMixedOrder.csv", "ones_place_LM_rs2.csv"),
    "HM": ("HighMixedOrder.csv", "ones_place_HM_rs2.csv"),
}


class OrderDataError(ValueError):
    """A bad order or location file; the message names the file, the line and the problem."""


@dataclass(frozen=True)
class OrderSet:
    """One order set, with the derived structures of §2.2."""

    name: str
    ship_ids: tuple[str, ...]
    """uniq_ship: shipments in order of first appearance (the FR action index)."""
    type_ids: tuple[str, ...]
    """uniq_type: item types in order of first appearance (the PC action index)."""
    need: tuple[tuple[tuple[int, int], ...], ...]
    """Per shipment, its order lines in file order as (type index, pieces)."""
    locations: tuple[int, ...]
    """Per type, its storage location 0..5."""
    t_ofs: float
    """t_ofs in ksec of the terminal reward R_g (§15.2)."""

    @property
    def n_ship(self) -> int:
        return len(self.ship_ids)

    @property
    def n_type(self) -> int:
        return len(self.type_ids)

    @property
    def n_orders(self) -> int:
        return sum(len(lines) for lines in self.need)

    @property
    def n_items(self) -> int:
        return sum(count for lines in self.need for _, count in lines)

    def csv_text(self) -> str:
        """The order lines in the authors' CSV format (shipments in uniq_ship order, lines in file order)."""
        rows = [CSV_HEADER]
        for ship, lines in zip(self.ship_ids, self.need):
            rows.extend(f"{self.type_ids[t]},{count},{ship}" for t, count in lines)
        return "\n".join(rows) + "\n"

    def locations_text(self) -> str:
        """The storage locations in the authors' one-integer-per-line format."""
        return "\n".join(str(loc) for loc in self.locations) + "\n"

    @property
    def sha256(self) -> str:
        """sha256 of the canonical content (CSV text + locations text), independent of file formatting."""
        digest = hashlib.sha256()
        digest.update(self.csv_text().encode())
        digest.update(b"--\n")
        digest.update(self.locations_text().encode())
        return digest.hexdigest()

    def id(self) -> dict[str, object]:
        """The order set's id, carried by recordings, checkpoints and results."""
        return {
            "name": self.name,
            "sha256": self.sha256,
            "n_ship": self.n_ship,
            "n_type": self.n_type,
            "n_items": self.n_items,
        }

    def backend_args(self) -> tuple[list[list[int]], list[list[int]], list[int]]:
        """(ship_types, ship_counts, type_locations): the constructor arguments of a simulator backend."""
        ship_types = [[t for t, _ in lines] for lines in self.need]
        ship_counts = [[c for _, c in lines] for lines in self.need]
        return ship_types, ship_counts, list(self.locations)


def default_order_dir() -> Path:
    """$AOPE_ORDER_DIR, else ../shared/order_data relative to the repository root."""
    env = os.environ.get("AOPE_ORDER_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "order_data"


def load_orders(spec: str, locations: str | os.PathLike[str] | None = None, t_ofs: float | None = None) -> OrderSet:
    """Load or generate an order set (see the module docstring for the specs)."""
    if spec in _AUTHORS_FILES:
        if locations is not None:
            raise OrderDataError(f"--orders {spec} brings its own storage locations; --locations is not used with it")
        directory = default_order_dir()
        csv_name, loc_name = _AUTHORS_FILES[spec]
        order_set = _read_files(spec, directory / csv_name, directory / loc_name)
    elif spec.startswith("generated:"):
        order_set = _generate_from_spec(spec)
    else:
        if locations is None and not (spec.endswith(".csv") or Path(spec).exists()):
            raise OrderDataError(f"--orders {spec}: not a known order set; expected {', '.join(_AUTHORS_FILES)}, "
                                 "generated:low-mix:SEED, generated:high-mix:SEED or PATH.csv with --locations PATH")
        if locations is None:
            raise OrderDataError(f"--orders {spec}: a user order file needs --locations PATH (one location per type)")
        order_set = _read_files(Path(spec).stem, Path(spec), Path(locations))
    if t_ofs is not None:
        if not (t_ofs > 0):
            raise OrderDataError(f"t_ofs must be a positive number of ksec, got {t_ofs!r}")
        order_set = _with_t_ofs(order_set, float(t_ofs))
    return order_set


@dataclass(frozen=True, kw_only=True)
class OrdersConfig:
    """Which order set a command's episodes run on: load_orders' arguments as options."""

    orders: str = option("LM", help="LM | HM | PATH.csv | generated:low-mix:SEED | generated:high-mix:SEED")
    locations: str | None = option(None, help="storage-location file (one integer 0..5 per type) for PATH.csv")
    t_ofs: float | None = option(None, help="t_ofs in ksec of the terminal reward for user data (LM/HM: their own)")

    def load_orders(self) -> OrderSet:
        return load_orders(self.orders, locations=self.locations, t_ofs=self.t_ofs)


def _with_t_ofs(order_set: OrderSet, t_ofs: float) -> OrderSet:
    return OrderSet(order_set.name, order_set.ship_ids, order_set.type_ids, order_set.need, order_set.locations, t_ofs)


def _read_text(path: Path, what: str) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        hint = " (set AOPE_ORDER_DIR or put ../shared/order_data beside the repository)" if what == "order" else ""
        raise OrderDataError(f"{path}: {what} file not found{hint}") from None
    except (OSError, UnicodeDecodeError) as error:
        raise OrderDataError(f"{path}: cannot read the {what} file: {error}") from None


def _read_files(name: str, csv_path: Path, loc_path: Path) -> OrderSet:
    ship_ids, type_ids, need = _parse_orders(csv_path, _read_text(csv_path, "order"))
    locations = _parse_locations(loc_path, _read_text(loc_path, "locations"), len(type_ids))
    return OrderSet(name, ship_ids, type_ids, need, locations, KNOWN_T_OFS.get(name, DEFAULT_T_OFS))


def _parse_orders(path: Path, text: str) -> tuple[tuple[str, ...], tuple[str, ...], tuple[tuple[tuple[int, int], ...], ...]]:
    lines = text.splitlines()
    if not lines or lines[0].strip().lstrip("\ufeff") != CSV_HEADER:
        got = lines[0].strip() if lines else "an empty file"
        raise OrderDataError(f"{path} line 1: header must be '{CSV_HEADER}', got '{got}'")
    ship_index: dict[str, int] = {}
    type_index: dict[str, int] = {}
    need: list[list[tuple[int, int]]] = []
    seen: dict[tuple[str, str], int] = {}
    for number, raw in enumerate(lines[1:], start=2):
        if not raw.strip():
            continue
        fields = [f.strip() for f in raw.split(",")]
        if len(fields) != 3 or not fields[0] or not fields[2]:
            raise OrderDataError(f"{path} line {number}: expected 'product_id,orders,ship_id', got '{raw.strip()}'")
        product, count_text, ship = fields
        try:
            count = int(count_text)
        except ValueError:
            raise OrderDataError(f"{path} line {number}: orders must be a positive integer, got '{count_text}'") from None
        if count <= 0:
            raise OrderDataError(f"{path} line {number}: orders must be a positive integer, got '{count_text}'")
        if (ship, product) in seen:
            raise OrderDataError(
                f"{path} line {number}: duplicate order line for shipment '{ship}' and type '{product}'"
                f" (first on line {seen[(ship, product)]})"
            )
        seen[(ship, product)] = number
        if ship not in ship_index:
            ship_index[ship] = len(ship_index)
            need.append([])
        if product not in type_index:
            type_index[product] = len(type_index)
        need[ship_index[ship]].append((type_index[product], count))
    if not need:
        raise OrderDataError(f"{path}: no order lines after the header")
    return tuple(ship_index), tuple(type_index), tuple(tuple(lines) for lines in need)


def _parse_locations(path: Path, text: str, n_type: int) -> tuple[int, ...]:
    # the authors' files have no final newline: read the non-empty lines in order (§2.1, Q31)
    entries = [(number, raw.strip()) for number, raw in enumerate(text.splitlines(), start=1) if raw.strip()]
    locations = []
    for number, value in entries:
        try:
            location = int(value)
        except ValueError:
            raise OrderDataError(f"{path} line {number}: storage location must be an integer 0..5, got '{value}'") from None
        if not 0 <= location < N_LOCATIONS:
            raise OrderDataError(f"{path} line {number}: storage location must be 0..5, got {location}")
        locations.append(location)
    if len(locations) != n_type:
        raise OrderDataError(
            f"{path}: {len(locations)} storage locations for {n_type} item types; one line per type is expected"
        )
    return tuple(locations)


@dataclass(frozen=True)
class _MixProfile:
    """The counts of one of the paper's order sets (§2.3), which a generated set reproduces exactly."""

    n_orders: int
    n_items: int
    n_type: int
    n_ship: int
    min_lines: int
    max_lines: int
    popularity_sigma: float
    """Spread of the log-normal type popularity: LM's items per type are 6..30, HM's 1..11."""


_PROFILES = {
    "low-mix": _MixProfile(179, 201, 16, 42, 2, 10, 0.6),
    "high-mix": _MixProfile(186, 200, 95, 41, 1, 9, 0.5),
}


def _generate_from_spec(spec: str) -> OrderSet:
    parts = spec.split(":")
    if len(parts) != 3 or parts[1] not in _PROFILES:
        raise OrderDataError(f"--orders {spec}: expected generated:low-mix:SEED or generated:high-mix:SEED")
    try:
        seed = int(parts[2])
    except ValueError:
        raise OrderDataError(f"--orders {spec}: the seed must be an integer, got '{parts[2]}'") from None
    return generate_orders(parts[1], seed)


def generate_orders(mix: str, seed: int) -> OrderSet:
    """Draw an order set with exactly the counts of the paper's LM ('low-mix') or HM ('high-mix') data,
    per-shipment spreads in the same ranges, and uniform storage locations. Deterministic in the seed."""
    profile = _PROFILES[mix]
    rng = np.random.default_rng(seed)
    lines_per_ship = _split_lines(profile, rng)
    popularity = rng.lognormal(0.0, profile.popularity_sigma, profile.n_type)
    ship_types = [
        list(rng.choice(profile.n_type, size=n, replace=False, p=popularity / popularity.sum())) for n in lines_per_ship
    ]
    _cover_every_type(ship_types, profile.n_type, rng)
    doubles = set(rng.choice(profile.n_orders, size=profile.n_items - profile.n_orders, replace=False).tolist())
    # type ids are numbered in first-appearance order so that uniq_type is simply 0..n_type-1
    first_seen: dict[int, int] = {}
    for types in ship_types:
        for t in types:
            first_seen.setdefault(int(t), len(first_seen))
    need = []
    line = 0
    for types in ship_types:
        lines = []
        for t in types:
            lines.append((first_seen[int(t)], 2 if line in doubles else 1))
            line += 1
        need.append(tuple(lines))
    locations = tuple(int(x) for x in rng.integers(0, N_LOCATIONS, profile.n_type))
    return OrderSet(
        name=f"generated:{mix}:{seed}",
        ship_ids=tuple(f"G{s + 1:03d}" for s in range(profile.n_ship)),
        type_ids=tuple(f"T{t + 1:04d}" for t in range(profile.n_type)),
        need=tuple(need),
        locations=locations,
        t_ofs=KNOWN_T_OFS[f"generated:{mix}"],
    )


def _split_lines(profile: _MixProfile, rng: np.random.Generator) -> list[int]:
    """Order lines per shipment within [min_lines, max_lines], summing to n_orders."""
    counts = [profile.min_lines] * profile.n_ship
    for _ in range(profile.n_orders - profile.min_lines * profile.n_ship):
        open_ships = [s for s, c in enumerate(counts) if c < profile.max_lines]
        counts[int(rng.choice(open_ships))] += 1
    return counts


def _cover_every_type(ship_types: list[list[int]], n_type: int, rng: np.random.Generator) -> None:
    """Swap order lines until every type is ordered at least once (so the set has exactly n_type types)."""
    usage = np.bincount([t for types in ship_types for t in types], minlength=n_type)
    for missing in np.flatnonzero(usage == 0):
        while True:
            ship = int(rng.integers(len(ship_types)))
            slot = int(rng.integers(len(ship_types[ship])))
            old = ship_types[ship][slot]
            if usage[old] > 1 and missing not in ship_types[ship]:
                ship_types[ship][slot] = int(missing)
                usage[old] -= 1
                usage[missing] += 1
                break
