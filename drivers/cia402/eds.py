"""A CiA 402 drive's object dictionary from its EDS file, checked against what this stack uses.

Method: canopen reads the file (canopen.objectdictionary.import_od(path, node_id): CiA 306
electronic data sheet, an INI file of one section per object and sub-object, DataType,
AccessType, DefaultValue with $NODEID-relative COB-IDs, PDOMapping). Then every object the CiA
402 master (drivers.cia402.master) or the virtual drive (drivers.cia402.device) touches must be
there with the type it is written and read as, writable where it is written over SDO, and
PDO-mappable where it is mapped (MASTER_NEEDS, DEVICE_NEEDS); the PDO mapping parameters must
hold as many entries as the master maps; the supported drive modes (0x6502) must have bit 7
(cyclic synchronous position) set in the file's DefaultValue. A break is one EdsError (a
ConfigError: exit code 2) naming the file, the object (index:sub-index and name) and why.

Scaling (CiA 402 / IEC 61800-7-201, the factor group): position encoder resolution 0x608F =
encoder increments (sub 1) per motor revolutions (sub 2); gear ratio 0x6091 = motor revolutions
(sub 1) per driving-shaft revolutions (sub 2); feed constant 0x6092 = feed in position units
(sub 1) per driving-shaft revolutions (sub 2). The drive converts position units to increments
with the position factor = resolution * gear ratio / feed constant [increments per position
unit], so one revolution of the driving shaft is `feed` position units, and without a feed
constant (a drive that counts in increments) resolution * gear ratio position units. The
position units per revolution come from the file only when it gives the encoder resolution
(both sub-indices' DefaultValue; without it the factor group is a drive's unconfigured 1:1
placeholder); a joint's scale [position units per joint unit] is that over the joint's
units_per_revolution (2 pi rad for a revolute joint driven by the shaft; a screw's lead in m).
"""

from __future__ import annotations

import configparser
import logging
from dataclasses import dataclass
from pathlib import Path

from canopen import objectdictionary as cod

from drivers.cia402 import od
from drivers.errors import EdsError

log = logging.getLogger(__name__)

TYPE_NAMES = {cod.BOOLEAN: "BOOLEAN", cod.INTEGER8: "INTEGER8", cod.INTEGER16: "INTEGER16",
              cod.INTEGER32: "INTEGER32", cod.UNSIGNED8: "UNSIGNED8", cod.UNSIGNED16: "UNSIGNED16",
              cod.UNSIGNED32: "UNSIGNED32", cod.REAL32: "REAL32", cod.VISIBLE_STRING: "VISIBLE_STRING",
              cod.DOMAIN: "DOMAIN", cod.REAL64: "REAL64", cod.INTEGER64: "INTEGER64", cod.UNSIGNED64: "UNSIGNED64"}
WRITABLE = {"rw", "wo", "rww", "rwr"}  # CiA 306 AccessType values an SDO download may write
MAPPED_ENTRIES = 2  # the master maps two objects into RPDO1 and two into TPDO1
COB_ID_MASK = 0x7FF  # an 11-bit CAN identifier (the COB-ID's bits 0..10)


@dataclass(frozen=True)
class Need:
    """An object the stack uses: index, sub (sub-index), dtype (CiA 301 data type), name (the
    standard's), use: "rpdo"/"tpdo" (mapped into a PDO: must be PDO-mappable), "write" (written
    over SDO: must be writable), "read" (read over SDO or served by the virtual drive)."""

    index: int
    sub: int
    dtype: int
    name: str
    use: str


def _pdo_needs(comm: int, mapping: int, kind: str) -> list[Need]:
    return [Need(comm, 1, cod.UNSIGNED32, f"{kind}1 COB-ID", "write"),
            Need(comm, 2, cod.UNSIGNED8, f"{kind}1 transmission type", "write"),
            Need(mapping, 0, cod.UNSIGNED8, f"{kind}1 number of mapped objects", "write")] + [
            Need(mapping, n, cod.UNSIGNED32, f"{kind}1 mapped object {n}", "write") for n in range(1, MAPPED_ENTRIES + 1)]


# What drivers.cia402.master uses: SDO writes of its set-up, the PDO1 pair it maps, the objects
# mapped into them; and the supported drive modes, for the CSP check.
MASTER_NEEDS = (
    Need(od.CONTROLWORD, 0, cod.UNSIGNED16, "Controlword", "rpdo"),
    Need(od.TARGET_POSITION, 0, cod.INTEGER32, "Target position", "rpdo"),
    Need(od.STATUSWORD, 0, cod.UNSIGNED16, "Statusword", "tpdo"),
    Need(od.POSITION_ACTUAL, 0, cod.INTEGER32, "Position actual value", "tpdo"),
    Need(od.MODES_OF_OPERATION, 0, cod.INTEGER8, "Modes of operation", "write"),
    Need(od.COMMUNICATION_CYCLE, 0, cod.UNSIGNED32, "Communication cycle period", "write"),
    Need(od.INTERPOLATION_PERIOD, 1, cod.UNSIGNED8, "Interpolation time period value", "write"),
    Need(od.FOLLOWING_ERROR_WINDOW, 0, cod.UNSIGNED32, "Following error window", "write"),
    Need(od.FOLLOWING_ERROR_TIMEOUT, 0, cod.UNSIGNED16, "Following error time out", "write"),
    Need(od.CONSUMER_HEARTBEAT, 1, cod.UNSIGNED32, "Consumer heartbeat time 1", "write"),
    Need(od.PRODUCER_HEARTBEAT, 0, cod.UNSIGNED16, "Producer heartbeat time", "write"),
    Need(od.SUPPORTED_DRIVE_MODES, 0, cod.UNSIGNED32, "Supported drive modes", "read"),
    *_pdo_needs(od.RPDO_COMM, od.RPDO_MAP, "RPDO"),
    *_pdo_needs(od.TPDO_COMM, od.TPDO_MAP, "TPDO"),
)
# The virtual drive also records its fault's error code (0x603F) in its dictionary.
DEVICE_NEEDS = MASTER_NEEDS + (Need(od.ERROR_CODE, 0, cod.UNSIGNED16, "Error code", "read"),)
SCALING = ((od.POSITION_ENCODER_RESOLUTION, "Position encoder resolution"), (od.GEAR_RATIO, "Gear ratio"),
           (od.FEED_CONSTANT, "Feed constant"))


@dataclass(frozen=True)
class Scaling:
    """The factor group as the file gives it, each (sub 1, sub 2) or None: resolution
    [increments, motor revolutions], gear [motor revolutions, shaft revolutions], feed [position
    units, shaft revolutions]."""

    resolution: tuple[int, int] | None = None
    gear: tuple[int, int] | None = None
    feed: tuple[int, int] | None = None

    def units_per_revolution(self) -> float | None:
        """Position units per revolution of the driving shaft (None: the file gives no scaling)."""
        if self.resolution is None:
            return None
        if self.feed is not None:
            return self.feed[0] / self.feed[1]
        gear = self.gear or (1, 1)
        return self.resolution[0] / self.resolution[1] * gear[0] / gear[1]

    def describe(self) -> str:
        parts = [f"0x{index:04X} {name} {v[0]}/{v[1]}" for (index, name), v in
                 zip(SCALING, (self.resolution, self.gear, self.feed)) if v is not None]
        return ", ".join(parts) or "no factor group"


def read_dictionary(path: str | Path, node_id: int) -> cod.ObjectDictionary:
    """The file's object dictionary for node `node_id` ($NODEID resolved), unchecked; EdsError
    if it cannot be read as an EDS."""
    path = Path(path)
    if not path.is_file():
        raise EdsError(str(path), "EDS file not found")
    if path.suffix.lower() not in (".eds", ".dcf"):
        raise EdsError(str(path), "not an EDS file (canopen reads .eds and .dcf)")
    try:
        return cod.import_od(str(path), node_id)
    except (OSError, UnicodeDecodeError) as exc:
        raise EdsError(str(path), f"cannot read it ({type(exc).__name__}: {exc})") from None
    except configparser.Error as exc:
        raise EdsError(str(path), f"not an EDS file: {' '.join(str(exc).split())}") from None
    except (ValueError, KeyError, cod.ObjectDictionaryError) as exc:
        raise EdsError(str(path), f"canopen cannot read it ({type(exc).__name__}: {exc})") from None


def _entry(d: cod.ObjectDictionary, index: int, sub: int):
    """The file's variable index:sub (an object without sub-objects is its own sub 0), or None."""
    if index not in d:
        return None
    obj = d[index]
    if isinstance(obj, cod.ODVariable):
        return obj if sub == 0 else None
    return obj[sub] if sub in obj else None


def _fail(path, need: Need, reason: str, var=None) -> EdsError:
    return EdsError(str(path), reason, need.index, need.sub, var.name if var is not None else need.name)


def _type_name(dtype) -> str:
    return TYPE_NAMES.get(dtype, f"0x{dtype:04X}" if isinstance(dtype, int) else str(dtype))


def check_need(d: cod.ObjectDictionary, path, need: Need) -> None:
    """EdsError unless the file has `need` as the stack uses it."""
    var = _entry(d, need.index, need.sub)
    if var is None:
        what = "object" if need.index not in d else "sub-index"
        raise _fail(path, need, f"no such {what} in the file; the CiA 402 master needs it ({_use(need)})")
    if var.data_type != need.dtype:
        raise _fail(path, need, f"DataType is {_type_name(var.data_type)}, the master uses it as "
                                f"{_type_name(need.dtype)}", var)
    if need.use in ("rpdo", "tpdo") and not var.pdo_mappable:
        raise _fail(path, need, f"not PDO-mappable (PDOMapping=0); the master maps it into {need.use.upper()}1", var)
    if need.use == "write" and var.access_type not in WRITABLE:
        raise _fail(path, need, f"AccessType {var.access_type}: the master writes it over SDO", var)


def _use(need: Need) -> str:
    return {"rpdo": "mapped into RPDO1", "tpdo": "mapped into TPDO1", "write": "written over SDO at set-up",
            "read": "read"}[need.use]


def check_csp(d: cod.ObjectDictionary, path) -> None:
    """EdsError unless 0x6502's DefaultValue has bit 7 (cyclic synchronous position) set."""
    need = Need(od.SUPPORTED_DRIVE_MODES, 0, cod.UNSIGNED32, "Supported drive modes", "read")
    var = _entry(d, need.index, 0)
    if var.default is None:
        raise _fail(path, need, "gives no DefaultValue: whether the drive supports cyclic synchronous position "
                                "(bit 7) cannot be checked", var)
    if not var.default >> od.CSP_SUPPORTED_BIT & 1:
        raise _fail(path, need, f"DefaultValue 0x{var.default:X} lacks bit {od.CSP_SUPPORTED_BIT}: the drive does not "
                                f"support cyclic synchronous position (mode {od.CSP})", var)


def check_pdos(d: cod.ObjectDictionary, path) -> None:
    """EdsError unless every PDO communication parameter has its mapping parameter (canopen
    builds them in pairs) and PDO1's mapping can hold the master's entries (number of entries'
    HighLimit, if the file gives one)."""
    for comm, mapping, kind in ((od.RPDO_COMM, od.RPDO_MAP, "RPDO"), (od.TPDO_COMM, od.TPDO_MAP, "TPDO")):
        for n in range(512):
            if comm + n in d and mapping + n not in d:
                raise EdsError(str(path), f"{kind}{n + 1}'s communication parameter 0x{comm + n:04X} is in the file, "
                                          f"its mapping parameter is not", mapping + n, 0, f"{kind}{n + 1} mapping")
        count = _entry(d, mapping, 0)
        if count.max is not None and count.max < MAPPED_ENTRIES:
            raise EdsError(str(path), f"HighLimit {count.max}: the mapping holds fewer than the {MAPPED_ENTRIES} "
                                      f"objects the master maps into {kind}1", mapping, 0, count.name)


def check_device_defaults(d: cod.ObjectDictionary, path) -> None:
    """EdsError unless the PDO parameters the master reads from a virtual drive have a
    DefaultValue (the virtual drive serves its file's defaults)."""
    for need in DEVICE_NEEDS:
        if need.index in (od.RPDO_COMM, od.TPDO_COMM, od.RPDO_MAP, od.TPDO_MAP) and need.sub <= 2:
            var = _entry(d, need.index, need.sub)
            if var.default is None:
                raise _fail(path, need, "gives no DefaultValue: a virtual drive has nothing to answer the master's "
                                        "read of its PDO set-up with", var)


def _pair(d: cod.ObjectDictionary, path, index: int, name: str) -> tuple[int, int] | None:
    """(sub 1, sub 2) defaults of a factor-group object; None if absent or without defaults;
    EdsError for a zero or a wrong type."""
    if index not in d:
        return None
    values = []
    for sub in (1, 2):
        need = Need(index, sub, cod.UNSIGNED32, name, "read")
        var = _entry(d, index, sub)
        if var is None or var.default is None:
            return None
        if var.data_type != cod.UNSIGNED32:
            raise _fail(path, need, f"DataType is {_type_name(var.data_type)}, CiA 402 defines it as UNSIGNED32", var)
        if var.default <= 0:
            raise _fail(path, need, f"DefaultValue {var.default}: a ratio of the factor group must be > 0", var)
        values.append(int(var.default))
    return values[0], values[1]


def read_scaling(d: cod.ObjectDictionary, path) -> Scaling:
    """The factor group (0x608F, 0x6091, 0x6092) as the file gives it."""
    return Scaling(*(_pair(d, path, index, name) for index, name in SCALING))


def check_dictionary(d: cod.ObjectDictionary, path, needs=MASTER_NEEDS) -> None:
    """EdsError at the first object of `needs` the file breaks, then the CSP bit and the PDOs."""
    for need in needs:
        check_need(d, path, need)
    check_csp(d, path)
    check_pdos(d, path)


@dataclass(frozen=True)
class DriveEds:
    """A checked EDS: path, the node it was read for, its scaling, and the COB-IDs (11 bits)
    its RPDO1 and TPDO1 default to (what a virtual drive of it uses)."""

    path: str
    node_id: int
    scaling: Scaling
    cob_ids: tuple[int, int] = (0, 0)


def load_drive_eds(path: str | Path, node_id: int) -> DriveEds:
    """The file read for node `node_id` and checked for both master and virtual drive
    (DEVICE_NEEDS, CSP, PDOs, the defaults a virtual drive serves); EdsError at the first break."""
    d = read_dictionary(path, node_id)
    check_dictionary(d, path, DEVICE_NEEDS)
    check_device_defaults(d, path)
    scaling = read_scaling(d, path)
    log.debug("%s (node %d): %s", path, node_id, scaling.describe())
    cob_ids = tuple(int(d[comm][1].default) & COB_ID_MASK for comm in (od.RPDO_COMM, od.TPDO_COMM))
    return DriveEds(str(path), node_id, scaling, cob_ids)


def builtin_cob_ids(node_id: int) -> tuple[int, int]:
    """The RPDO1 and TPDO1 COB-IDs of the built-in dictionary (the predefined connection set)."""
    return 0x200 + node_id, 0x180 + node_id


def shared_cob_id(loaded: DriveEds, others: dict[int, str]) -> EdsError | None:
    """An EdsError if the file's RPDO1 or TPDO1 COB-ID is one of `others` (COB-ID -> the joint
    that has it): an absolute COB-ID in a file shared by several nodes, where CiA 306 writes
    $NODEID+0x..."""
    for (comm, kind), cob in zip(((od.RPDO_COMM, "RPDO1"), (od.TPDO_COMM, "TPDO1")), loaded.cob_ids):
        if cob in others:
            return EdsError(loaded.path, f"DefaultValue gives node {loaded.node_id} COB-ID 0x{cob:03X}, that of "
                                         f"{others[cob]} too (write it relative: $NODEID+0x...)", comm, 1,
                            f"{kind} COB-ID")
    return None


def drive_dictionary(eds_path: str, node_id: int, needs=MASTER_NEEDS) -> cod.ObjectDictionary:
    """The dictionary of node `node_id`: its EDS file's (checked against `needs`) if eds_path,
    else the built-in one (drivers.cia402.od)."""
    if not eds_path:
        return od.cia402_dictionary(node_id)
    d = read_dictionary(eds_path, node_id)
    check_dictionary(d, eds_path, needs)
    return d


def export_builtin(dest: str | Path, node_id: int = 1) -> Path:
    """The built-in dictionary written as an EDS file by canopen's exporter (CiA 306), at dest."""
    cod.export_od(od.cia402_dictionary(node_id), str(dest), doc_type="eds")
    return Path(dest)


__all__ = ["DEVICE_NEEDS", "MASTER_NEEDS", "DriveEds", "EdsError", "Need", "Scaling", "check_dictionary",
           "drive_dictionary", "export_builtin", "load_drive_eds", "read_dictionary", "read_scaling"]
