"""What re-simulating a bag's episodes needs besides its messages (no ROS import): the order data, attached to the
file, and the REPLAY_METADATA record. Both writers put them before the first episode, so that a bag cut short still
has them; the recorder writes the record again, fuller, when the bag is finished. Bags recorded before the crash-safe
bags (tracker 16) have them at the end of the file only: they read the same (tests/test_bag_compat.py).
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

from aope_interfaces_py import codec
from aope_sim_node.recording.bag_reader import McapFile
from aope_sim_node.recording.bag_writer import BagFileWriter
from aope_sim_node.recording.errors import BagError
from aope_sim_node.sim.orders import OrderSet, load_orders

__all__ = ["LOCATIONS_ATTACHMENT", "ORDERS_ATTACHMENT", "REPLAY_METADATA", "orders_from_bag", "replay_metadata",
           "write_replay_data"]

REPLAY_METADATA = "aope"
"""MCAP Metadata record with what re-simulating the bag's episodes needs besides its messages. A recorder writes it
before the first episode (with the order data) and again, with the run's seeds and policies, when the bag is
finished: the last one counts."""
ORDERS_ATTACHMENT = "orders.csv"
LOCATIONS_ATTACHMENT = "locations.csv"


def replay_metadata(orders: OrderSet | None, values: dict[str, str]) -> dict[str, str]:
    """The REPLAY_METADATA record: wire_version, the orders id, sha256 and t_ofs (when the order data is attached)
    and the caller's values (run, seeds, policies, sim_version, ...)."""
    metadata = {"wire_version": str(codec.WIRE_VERSION)}
    if orders is not None:
        metadata.update({"orders": orders.name, "orders_sha256": orders.sha256, "t_ofs": repr(orders.t_ofs),
                         "n_ship": str(orders.n_ship), "n_type": str(orders.n_type), "n_items": str(orders.n_items)})
    return metadata | values


def write_replay_data(writer: BagFileWriter, orders: OrderSet | None, values: dict[str, str]) -> None:
    """Attach the order data (CSV in the authors' format, storage locations) and write the REPLAY_METADATA record
    (replay_metadata). Written before the first episode, so that a bag cut short still has them; the applied
    actions and each episode's seed are in its messages (its start message comes first)."""
    if orders is not None:
        writer.attach(ORDERS_ATTACHMENT, "text/csv", orders.csv_text().encode())
        writer.attach(LOCATIONS_ATTACHMENT, "text/csv", orders.locations_text().encode())
    writer.add_metadata(REPLAY_METADATA, replay_metadata(orders, values))


def orders_from_bag(file: McapFile) -> OrderSet:
    """The order set a bag file was recorded with, rebuilt from its attachments and checked against its sha256
    (the last REPLAY_METADATA record's: a recorder writes one before the first episode and a fuller one at the
    end, which names no order set when the episodes were of another one). A bag cut short has only the first:
    re-simulate an episode with it when its start message's orders_sha256 is the same."""
    metadata = file.metadata.get(REPLAY_METADATA)
    if (metadata is None or "orders_sha256" not in metadata or ORDERS_ATTACHMENT not in file.attachments
            or LOCATIONS_ATTACHMENT not in file.attachments):
        raise BagError(f"{file.path}: no order data attached (record {REPLAY_METADATA!r} and "
                       f"{ORDERS_ATTACHMENT}/{LOCATIONS_ATTACHMENT})")
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", metadata.get("orders", "orders"))
    with tempfile.TemporaryDirectory() as directory:
        orders_path = Path(directory) / f"{name}.csv"
        locations_path = Path(directory) / "locations.csv"
        orders_path.write_bytes(file.attachments[ORDERS_ATTACHMENT])
        locations_path.write_bytes(file.attachments[LOCATIONS_ATTACHMENT])
        orders = load_orders(str(orders_path), locations=locations_path, t_ofs=float(metadata["t_ofs"]))
    if orders.sha256 != metadata.get("orders_sha256"):
        raise BagError(f"{file.path}: attached order data has sha256 {orders.sha256}, the bag says "
                       f"{metadata.get('orders_sha256')}")
    return OrderSet(metadata.get("orders", orders.name), orders.ship_ids, orders.type_ids, orders.need,
                    orders.locations, orders.t_ofs)
