"""The object dictionary of a CiA 402 servo drive, as far as this stack uses it.

Built in code so that master and virtual drive share one definition without a file; it is the
default, and a drive's own EDS file can take its place (drivers.cia402.eds: ``eds`` in the drives
config). Indices and meanings follow CiA 301 (communication) and CiA 402 (drive profile). The
objects carry what an EDS says of them too: PDO-mappable flags (CiA 402's mapping column for
the objects this stack maps), the predefined connection set's COB-IDs as $NODEID-relative
defaults (CiA 306), and the supported drive modes (0x6502, bit 7: cyclic synchronous position),
so that canopen's exporter writes a standard EDS of it (canopen.objectdictionary.export_od).
"""

from __future__ import annotations

from canopen import objectdictionary as od

CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
FOLLOWING_ERROR_WINDOW = 0x6065
FOLLOWING_ERROR_TIMEOUT = 0x6066
TARGET_POSITION = 0x607A
FOLLOWING_ERROR_ACTUAL = 0x60F4
ERROR_CODE = 0x603F
INTERPOLATION_PERIOD = 0x60C2
SUPPORTED_DRIVE_MODES = 0x6502
POSITION_ENCODER_RESOLUTION = 0x608F
GEAR_RATIO = 0x6091
FEED_CONSTANT = 0x6092
ERROR_REGISTER = 0x1001
CONSUMER_HEARTBEAT = 0x1016
PRODUCER_HEARTBEAT = 0x1017
SYNC_COB_ID = 0x1005
COMMUNICATION_CYCLE = 0x1006
RPDO_COMM, RPDO_MAP = 0x1400, 0x1600
TPDO_COMM, TPDO_MAP = 0x1800, 0x1A00

CSP = 8  # modes of operation: cyclic synchronous position
CSP_SUPPORTED_BIT = 7  # 0x6502 bit 7: cyclic synchronous position mode supported (CiA 402)
PDO_MAPPABLE = {CONTROLWORD, STATUSWORD, MODES_OF_OPERATION, MODES_DISPLAY, POSITION_ACTUAL, VELOCITY_ACTUAL,
                TARGET_POSITION, FOLLOWING_ERROR_ACTUAL, ERROR_CODE}  # CiA 402's PDO mapping: optional or default


def _var(name, index, sub, dtype, access="rw", default=0):
    v = od.ODVariable(name, index, sub)
    v.data_type, v.access_type, v.default = dtype, access, default
    v.pdo_mappable = sub == 0 and index in PDO_MAPPABLE
    if default < 0:
        v.default_raw = str(default)  # an EDS writes a negative default in decimal (canopen's hex would be "0x-3")
    return v


def _relative_cob_id(record: od.ODRecord, base: int) -> None:
    """The record's COB-ID (sub-index 1) written as CiA 306 writes the predefined connection
    set: "$NODEID+0x..." relative to the node id (base: the COB-ID less the node id)."""
    record[1].default_raw = f"$NODEID+0x{base:X}"
    record[1].relative = True


def _add(d: od.ObjectDictionary, name, index, dtype, access="rw", default=0):
    d.add_object(_var(name, index, 0, dtype, access, default))


def _record(d: od.ObjectDictionary, name, index, subs):
    r = od.ODRecord(name, index)
    for sub, (sname, dtype, default) in enumerate(subs):
        r.add_member(_var(sname, index, sub, dtype, "rw", default))
    d.add_object(r)


def cia402_dictionary(node_id: int) -> od.ObjectDictionary:
    """The dictionary of one drive with node id `node_id` (PDO COB-IDs follow the predefined set)."""
    d = od.ObjectDictionary()
    d.node_id = node_id
    _add(d, "Device type", 0x1000, od.UNSIGNED32, "ro", 0x00020192)
    _add(d, "Error register", ERROR_REGISTER, od.UNSIGNED8, "ro")
    _add(d, "COB-ID SYNC", SYNC_COB_ID, od.UNSIGNED32, "rw", 0x80)
    _add(d, "Communication cycle period", COMMUNICATION_CYCLE, od.UNSIGNED32, "rw", 0)
    _record(d, "Consumer heartbeat time", CONSUMER_HEARTBEAT,
            [("Number of entries", od.UNSIGNED8, 1), ("Consumer heartbeat time 1", od.UNSIGNED32, 0)])
    _add(d, "Producer heartbeat time", PRODUCER_HEARTBEAT, od.UNSIGNED16, "rw", 0)
    pdo_comm = [("Highest sub-index", od.UNSIGNED8, 5), ("COB-ID", od.UNSIGNED32, 0),
                ("Transmission type", od.UNSIGNED8, 1), ("Inhibit time", od.UNSIGNED16, 0),
                ("Reserved", od.UNSIGNED8, 0), ("Event timer", od.UNSIGNED16, 0)]
    mapping = [("Number of entries", od.UNSIGNED8, 0)] + [(f"Mapping {i}", od.UNSIGNED32, 0) for i in range(1, 9)]
    for n in range(4):
        rcomm = [list(x) for x in pdo_comm]
        rcomm[1][2] = (0x200 + 0x100 * n + node_id) | (0x80000000 if n else 0)
        _record(d, f"RPDO{n + 1} communication", RPDO_COMM + n, [tuple(x) for x in rcomm])
        _relative_cob_id(d[RPDO_COMM + n], rcomm[1][2] - node_id)
        _record(d, f"RPDO{n + 1} mapping", RPDO_MAP + n, mapping)
        tcomm = [list(x) for x in pdo_comm]
        tcomm[1][2] = (0x180 + 0x100 * n + node_id) | (0x80000000 if n else 0)
        _record(d, f"TPDO{n + 1} communication", TPDO_COMM + n, [tuple(x) for x in tcomm])
        _relative_cob_id(d[TPDO_COMM + n], tcomm[1][2] - node_id)
        _record(d, f"TPDO{n + 1} mapping", TPDO_MAP + n, mapping)
    _add(d, "Error code", ERROR_CODE, od.UNSIGNED16, "ro")
    _add(d, "Controlword", CONTROLWORD, od.UNSIGNED16, "rw")
    _add(d, "Statusword", STATUSWORD, od.UNSIGNED16, "ro")
    _add(d, "Modes of operation", MODES_OF_OPERATION, od.INTEGER8, "rw")
    _add(d, "Modes of operation display", MODES_DISPLAY, od.INTEGER8, "ro")
    _add(d, "Position actual value", POSITION_ACTUAL, od.INTEGER32, "ro")
    _add(d, "Following error window", FOLLOWING_ERROR_WINDOW, od.UNSIGNED32, "rw", 0xFFFFFFFF)
    _add(d, "Following error time out", FOLLOWING_ERROR_TIMEOUT, od.UNSIGNED16, "rw", 0)
    _add(d, "Velocity actual value", VELOCITY_ACTUAL, od.INTEGER32, "ro")
    _add(d, "Target position", TARGET_POSITION, od.INTEGER32, "rw")
    _add(d, "Following error actual value", FOLLOWING_ERROR_ACTUAL, od.INTEGER32, "ro")
    _record(d, "Interpolation time period", INTERPOLATION_PERIOD,
            [("Highest sub-index", od.UNSIGNED8, 2), ("Interpolation time period value", od.UNSIGNED8, 2),
             ("Interpolation time index", od.INTEGER8, -3)])
    _add(d, "Supported drive modes", SUPPORTED_DRIVE_MODES, od.UNSIGNED32, "ro", 1 << CSP_SUPPORTED_BIT)
    return d
