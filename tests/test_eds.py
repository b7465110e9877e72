"""CiA 402 drives from their EDS file (drivers.cia402.eds): the built-in dictionary written by
canopen's exporter, a vendor's hand-written file, broken files (one line, exit code 2), and
lockstep executions of the default trajectory on master and virtual drives built from them."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from command import main

from drivers.cia402 import eds, od
from drivers.config import default_drives_path, load_drives_config
from drivers.errors import EdsError
from pbd import pipeline
from pbd.errors import ConfigError

VENDOR = Path(__file__).parent / "data" / "eds" / "vendor_drive.eds"
REVOLUTE = range(1, 8)  # node ids of the Panda's revolute joints (8: the finger, in m)
COUNT = 2 * np.pi / 2 ** 20  # [rad] one count of the shipped scale (2**20 counts per joint revolution)


def drives_config(tmp: Path, name: str, eds_file: Path | None = None, nodes=REVOLUTE, all_joints: bool = False,
                  drop_scale: bool = False) -> Path:
    """The shipped CiA 402 drives config written to tmp/name.toml, the EDS copied beside it and
    named relatively: in [protocol] (all_joints) or in the joints of `nodes`; drop_scale: those
    joints' scale lines removed (the EDS gives it)."""
    text = default_drives_path("cia402").read_text()
    if eds_file is not None:
        local = tmp / f"{name}.eds"
        local.write_bytes(eds_file.read_bytes())
        if all_joints:
            text = text.replace('family = "cia402"\n', f'family = "cia402"\neds = "{local.name}"\n')
        else:
            for n in nodes:
                text = text.replace(f"node_id = {n}\n", f'node_id = {n}\neds = "{local.name}"\n')
        if drop_scale:
            blocks = text.split("\n[[joints]]\n")  # the tables themselves, not a comment naming them
            for i, b in enumerate(blocks[1:], start=1):
                if int(re.search(r"^node_id = (\d+)$", b, re.M).group(1)) in nodes:
                    blocks[i] = re.sub(r"^scale = [0-9.]+\n", "", b, flags=re.M)
            text = "\n[[joints]]\n".join(blocks)
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


def vendor_variant(tmp: Path, name: str, old: str, new: str) -> Path:
    """The vendor file with one text replaced (it must occur exactly once)."""
    text = VENDOR.read_bytes().decode()
    assert text.count(old) == 1, old
    path = tmp / f"{name}.eds"
    path.write_bytes(text.replace(old, new).encode())
    return path


def sdo_requests(run_dir: Path) -> set[tuple[int, int, int]]:
    """(node id, index, sub-index) of every SDO request the master put on the bus (bus.log)."""
    out = set()
    for line in (run_dir / "bus.log").read_text().splitlines():
        m = re.search(r" 6([0-7][0-9A-F])#([0-9A-F]{16}) ", line)
        if m:
            data = bytes.fromhex(m.group(2))
            out.add((int(m.group(1), 16), int.from_bytes(data[1:3], "little"), data[3]))
    return out


def joints_csv(run_dir: Path) -> dict[str, np.ndarray]:
    """joints.csv's columns by name ([s], [rad] or [m])."""
    with open(run_dir / "joints.csv") as f:
        names = f.readline().strip().split(",")
    data = np.genfromtxt(run_dir / "joints.csv", delimiter=",", skip_header=1)
    return {n: data[:, i] for i, n in enumerate(names)}


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    """The built-in dictionary as canopen's exporter writes it (CiA 306 EDS)."""
    return eds.export_builtin(tmp_path_factory.mktemp("eds") / "builtin.eds", node_id=1)


@pytest.fixture(scope="module")
def builtin_run(default_trajectory_file, tmp_path_factory) -> Path:
    """The default trajectory executed in lockstep on the built-in dictionary."""
    out = tmp_path_factory.mktemp("builtin_run")
    run = pipeline.execute(default_trajectory_file, None, log=out)
    assert pipeline.completed(run.result.stop)
    return out


def test_the_exported_builtin_dictionary_passes_every_check_of_master_and_drive(exported):
    text = exported.read_text()
    assert "[6502]" in text and "$NODEID+0x180" in text and "PDOMapping=0x1" in text
    for node in (1, 5, 127):
        loaded = eds.load_drive_eds(exported, node)
        assert loaded.scaling.units_per_revolution() is None  # the built-in dictionary has no factor group
        d = eds.read_dictionary(exported, node)
        assert d[od.TPDO_COMM][1].default == 0x180 + node and d[od.RPDO_COMM][1].default == 0x200 + node
        assert d[od.SUPPORTED_DRIVE_MODES].default >> od.CSP_SUPPORTED_BIT & 1 == 1
        assert d[od.INTERPOLATION_PERIOD][2].default == -3  # 10**-3 s: the interpolation period is in ms
        assert all(d[n.index].pdo_mappable for n in eds.MASTER_NEEDS if n.use in ("rpdo", "tpdo"))


def test_a_vendor_file_with_comments_ranges_and_relative_ids_is_read_with_its_gear(tmp_path):
    d = eds.read_dictionary(VENDOR, 5)
    info = d.device_information
    assert d.comments.startswith("PBD-Servo 402") and info.vendor_number == 0xABC and info.nr_of_RXPDO == 2
    assert 1_000_000 in info.allowed_baudrates and 10_000 not in info.allowed_baudrates  # [bit/s]
    assert d[od.TPDO_COMM][1].default == 0x185 and d[od.RPDO_COMM + 1][1].default == 0x80000305
    assert d[od.CONTROLWORD].access_type == "rww" and d[od.POSITION_ACTUAL].access_type == "rwr"
    assert d[od.RPDO_MAP][0].max == 4 and d[od.PRODUCER_HEARTBEAT].max == 65535
    scaling = eds.load_drive_eds(VENDOR, 5).scaling
    assert scaling.resolution == (4096, 1) and scaling.gear == (256, 1) and scaling.feed is None
    assert scaling.units_per_revolution() == 2 ** 20  # counts per joint revolution
    cfg = load_drives_config(drives_config(tmp_path, "vendor", VENDOR))  # the shipped scale agrees with it
    assert [Path(j.eds).name for j in cfg.joints] == ["vendor.eds"] * 7 + [""]
    assert abs(cfg.joints[0].scale - 2 ** 20 / (2 * np.pi)) < 1e-3


def test_the_feed_constant_sets_the_position_units_per_revolution(tmp_path):
    feed = ("[60C2]", "[6092]\r\nParameterName=Feed constant\r\nObjectType=0x9\r\nSubNumber=3\r\n\r\n"
            "[6092sub0]\r\nParameterName=Highest sub-index supported\r\nObjectType=0x7\r\nDataType=0x0005\r\n"
            "AccessType=const\r\nDefaultValue=2\r\nPDOMapping=0\r\n\r\n[6092sub1]\r\nParameterName=Feed\r\n"
            "ObjectType=0x7\r\nDataType=0x0007\r\nAccessType=rw\r\nDefaultValue=360000\r\nPDOMapping=0\r\n\r\n"
            "[6092sub2]\r\nParameterName=Shaft revolutions\r\nObjectType=0x7\r\nDataType=0x0007\r\nAccessType=rw\r\n"
            "DefaultValue=1\r\nPDOMapping=0\r\n\r\n[60C2]")
    path = vendor_variant(tmp_path, "feed", *feed)
    scaling = eds.load_drive_eds(path, 1).scaling
    assert scaling.feed == (360000, 1) and scaling.units_per_revolution() == 360000  # millidegrees
    cfg = load_drives_config(drives_config(tmp_path, "feed", path, nodes=[1], drop_scale=True))
    assert cfg.joints[0].scale == pytest.approx(360000 / (2 * np.pi), rel=1e-12)
    assert cfg.joints[1].scale == 166886.0536  # a joint without eds keeps its own


BROKEN = {
    "a missing object": ("[607A]\r\nParameterName=Target position", "[2607]\r\nParameterName=Target position",
                         "0x607A:00 Target position", "no such object"),
    "a wrong type": ("ParameterName=Statusword\r\nObjectType=0x7\r\nDataType=0x0006",
                     "ParameterName=Statusword\r\nObjectType=0x7\r\nDataType=0x0007",
                     "0x6041:00 Statusword", "DataType is UNSIGNED32"),
    "a non-mappable object": ("AccessType=rwr\r\nDefaultValue=0\r\nPDOMapping=1\r\n\r\n[6065]",
                              "AccessType=rwr\r\nDefaultValue=0\r\nPDOMapping=0\r\n\r\n[6065]",
                              "0x6064:00 Position actual value", "not PDO-mappable"),
    "no CSP bit": ("DefaultValue=0x000003AD", "DefaultValue=0x0000032D", "0x6502:00 Supported drive modes",
                   "lacks bit 7"),
    "no default for the drive modes": ("DefaultValue=0x000003AD\r\n", "", "0x6502:00 Supported drive modes",
                                       "gives no DefaultValue"),
    "a read-only set-up object": ("ParameterName=Modes of operation\r\nObjectType=0x7\r\nDataType=0x0002\r\n"
                                  "AccessType=rww", "ParameterName=Modes of operation\r\nObjectType=0x7\r\n"
                                  "DataType=0x0002\r\nAccessType=ro", "0x6060:00 Modes of operation", "AccessType ro"),
    "too little mapping room": ("[1600sub0]\r\nParameterName=Number of mapped application objects in PDO\r\n"
                                "ObjectType=0x7\r\nDataType=0x0005\r\nAccessType=rw\r\nDefaultValue=2\r\nLowLimit=0\r\n"
                                "HighLimit=4", "[1600sub0]\r\nParameterName=Number of mapped application objects in PDO\r\n"
                                "ObjectType=0x7\r\nDataType=0x0005\r\nAccessType=rw\r\nDefaultValue=1\r\nLowLimit=0\r\n"
                                "HighLimit=1",
                                "0x1600:00", "fewer than the 2 objects"),
}


@pytest.mark.parametrize("fault", sorted(BROKEN))
def test_a_broken_file_gives_one_line_naming_the_object_and_exit_code_2(fault, tmp_path, default_trajectory_file,
                                                                         capsys):
    old, new, obj, why = BROKEN[fault]
    broken = vendor_variant(tmp_path, "broken", old, new)
    cfg = drives_config(tmp_path, "drives", broken)
    with pytest.raises(EdsError) as info:
        load_drives_config(cfg)
    assert isinstance(info.value, ConfigError) and info.value.exit_code == 2
    capsys.readouterr()
    assert main(["execute", str(default_trajectory_file), "--drives", str(cfg)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    line = err[0]
    assert obj in line and why in line and str(tmp_path / "drives.eds") in line
    assert re.search(re.escape(str(cfg)) + r":\d+:\d+ \[\[joints\]\] #1 \(panda_joint1\)", line), line


def test_a_missing_file_and_a_mit_family_with_an_eds_are_config_errors(tmp_path):
    cfg = drives_config(tmp_path, "drives", VENDOR, all_joints=True)
    (tmp_path / "drives.eds").unlink()
    with pytest.raises(EdsError, match=r"drives\.eds: EDS file not found \(the eds of .*drives\.toml:\d+:\d+ \[protocol\]"):
        load_drives_config(cfg)
    mit = tmp_path / "mit.toml"
    mit.write_text(default_drives_path("mit").read_text().replace("[protocol]\n", '[protocol]\neds = "x.eds"\n'))
    with pytest.raises(ConfigError, match=r"mit\.toml:\d+:\d+: .* eds = \"x\.eds\": an EDS describes a CANopen drive"):
        load_drives_config(mit)


def test_an_absolute_cob_id_in_a_file_shared_by_two_joints_is_refused(tmp_path):
    absolute = vendor_variant(tmp_path, "absolute", "DefaultValue=$NODEID+0x180", "DefaultValue=0x181")
    with pytest.raises(EdsError, match=r"drives\.eds: 0x1800:01 TPDO1 COB-ID: DefaultValue gives node 2 "
                                       r"COB-ID 0x181, that of panda_joint1 too .*\[\[joints\]\] #2 \(panda_joint2\)"):
        load_drives_config(drives_config(tmp_path, "drives", absolute))
    with pytest.raises(EdsError, match=r"node 7 COB-ID 0x188, that of panda_finger_joint1"):  # built-in's 0x188
        load_drives_config(drives_config(tmp_path, "drives", vendor_variant(
            tmp_path, "eight", "DefaultValue=$NODEID+0x180", "DefaultValue=$NODEID+0x181")))


def test_a_config_scale_that_disagrees_with_the_file_is_one_located_error(tmp_path):
    geared = vendor_variant(tmp_path, "geared", "DefaultValue=256", "DefaultValue=100")
    with pytest.raises(ConfigError, match=r"drives\.toml:\d+:\d+: \[\[joints\]\] #1 \(panda_joint1\) scale = "
                                          r"166886\.0536: disagrees with .*409600 position units per revolution"):
        load_drives_config(drives_config(tmp_path, "drives", geared))


def test_the_exported_file_on_every_joint_executes_as_the_builtin_dictionary(default_trajectory_file, exported,
                                                                              builtin_run, tmp_path):
    cfg = load_drives_config(drives_config(tmp_path, "exported", exported, all_joints=True))
    assert all(Path(j.eds).name == "exported.eds" for j in cfg.joints)
    run = pipeline.execute(default_trajectory_file, cfg, log=tmp_path / "run")
    assert pipeline.completed(run.result.stop)
    # same objects, same COB-IDs and defaults: the same frames, byte for byte
    assert (tmp_path / "run" / "joints.csv").read_bytes() == (builtin_run / "joints.csv").read_bytes()
    assert (tmp_path / "run" / "bus.log").read_bytes() == (builtin_run / "bus.log").read_bytes()


def test_a_geared_vendor_drive_gives_the_same_joint_motion(default_trajectory_file, builtin_run, tmp_path):
    # 4096 increments x 100:1 gear = 409600 counts per joint revolution (the shipped: 2**20), scale from the file
    geared = vendor_variant(tmp_path, "geared", "DefaultValue=256", "DefaultValue=100")
    cfg = load_drives_config(drives_config(tmp_path, "geared", geared, drop_scale=True))
    assert all(j.scale == pytest.approx(409600 / (2 * np.pi), rel=1e-12) for j in cfg.joints[:7])
    run = pipeline.execute(default_trajectory_file, cfg, log=tmp_path / "run")
    assert pipeline.completed(run.result.stop)
    mine, ref = joints_csv(tmp_path / "run"), joints_csv(builtin_run)
    # the arm holds the last setpoint until at rest as its encoder sees it: a coarser count can
    # see rest a few cycles apart; up to there the cycles are the same
    n = min(len(mine["t"]), len(ref["t"]))
    assert abs(len(mine["t"]) - len(ref["t"])) <= 3 and np.array_equal(mine["t"][:n], ref["t"][:n])
    mine, ref = {k: v[:n] for k, v in mine.items()}, {k: v[:n] for k, v in ref.items()}
    coarse = 2 * np.pi / 409600  # [rad] one count of the geared drive
    for name in [c for c in ref if c.endswith((".cmd", ".meas")) and "finger" not in c]:
        # the commands are the same; each measurement lies within a count of the coarser encoder
        tol = 1e-9 if name.endswith(".cmd") else coarse + COUNT
        assert np.max(np.abs(mine[name] - ref[name])) <= tol, name
    assert np.array_equal(mine["panda_finger_joint1.meas"], ref["panda_finger_joint1.meas"])
    # the master set up the file's two PDOs of each kind (the built-in dictionary has four), and
    # read the TPDO's inhibit time and event timer because the drive answered with the file's
    # transmission type 0xFF (the built-in's: 1, synchronous)
    requests = sdo_requests(tmp_path / "run")
    for node in REVOLUTE:
        assert (node, od.RPDO_COMM + 1, 1) in requests and (node, od.TPDO_MAP + 1, 0) in requests
        assert not {(node, index, 1) for index in (0x1402, 0x1403, 0x1802, 0x1803)} & requests
        assert (node, od.TPDO_COMM, 3) in requests and (node, od.TPDO_COMM, 5) in requests
    assert (8, 0x1403, 1) in requests and (8, od.TPDO_COMM, 3) not in requests  # the finger: built-in
