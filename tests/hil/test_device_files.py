"""The shipped EDS and DBC: current, importable, consistent with the mapping."""

from __future__ import annotations

import canopen
import cantools

from hil import protocol as p
from hil.device_files import DATA_DIR, DBC_NAME, EDS_NAME, dbc_text, eds_text


def test_shipped_files_are_generated_from_the_mapping():
    assert (DATA_DIR / EDS_NAME).read_text() == eds_text()
    assert (DATA_DIR / DBC_NAME).read_text() == dbc_text()


def test_eds_imports_with_the_cia301_and_cia408_objects():
    od = canopen.import_od(str(DATA_DIR / EDS_NAME), node_id=3)
    assert od[0x1000].default == p.DEVICE_TYPE
    assert od[0x1400][1].default == p.RPDO1_BASE + 3
    assert od[0x1800][1].default == p.TPDO1_BASE + 3
    assert od[0x1801][1].default == p.TPDO2_BASE + 3
    for idx in (0x1001, 0x1005, 0x1014, 0x1016, 0x1017, 0x1018, 0x6040, 0x6041, 0x6042,
                0x6043, 0x6300, 0x6301, 0x6381, 0x6500, 0x6501, 0x6601):  # fmt: skip
        assert idx in od, hex(idx)


def test_pdo_mappings_match_the_packed_frames():
    od = canopen.import_od(str(DATA_DIR / EDS_NAME), node_id=1)
    for mapping, frame in ((0x1600, p.RPDO1), (0x1A00, p.TPDO1), (0x1A01, p.TPDO2)):
        n = od[mapping][0].default
        bits = [od[mapping][i].default & 0xFF for i in range(1, n + 1)]
        assert sum(bits) == 8 * frame.size
        for i in range(1, n + 1):
            entry = od[mapping][i].default
            obj = od[entry >> 16]
            var = (
                obj[(entry >> 8) & 0xFF]
                if isinstance(
                    obj, canopen.objectdictionary.ODArray | canopen.objectdictionary.ODRecord
                )
                else obj
            )
            assert var.pdo_mappable and var.index == entry >> 16
            assert var.subindex == (entry >> 8) & 0xFF


def test_dbc_decodes_packed_frames():
    db = cantools.database.load_file(str(DATA_DIR / DBC_NAME))
    msg = db.get_message_by_frame_id(p.TPDO1_BASE + 2)
    d = msg.decode(p.pack_tpdo1(p.STATE_ACTIVE, -0.0123, 0.5))
    assert d["DeviceState"] == "ACTIVE" and d["SetpointTimeout"] == 0
    assert abs(d["PositionActual"] + 0.0123) < 1e-9 and d["SpoolActual"] == 0.5
    d2 = db.get_message_by_frame_id(p.TPDO2_BASE + 4).decode(p.pack_tpdo2(12.5e6, 3e5))
    assert d2["PressureA"] == 12.5e6 and d2["PressureB"] == 3e5


def test_canopen_pdo_maps_encode_the_same_bytes_as_our_packer():
    # The drive packs its cyclic frames with struct (9x cheaper per frame);
    # canopen's own PDO machinery, reading the EDS mapping, must agree.
    import can

    bus = can.Bus(interface="virtual", channel="pdo-eq")
    try:
        net = canopen.Network(bus)
        node = canopen.LocalNode(2, str(DATA_DIR / EDS_NAME))
        net.add_node(node)
        node.tpdo.read(from_od=True)
        node.rpdo.read(from_od=True)
        t1, t2, r1 = node.tpdo[1], node.tpdo[2], node.rpdo[1]
        assert t1.cob_id == p.TPDO1_BASE + 2 and t2.cob_id == p.TPDO2_BASE + 2
        t1["Status word"].raw = p.STATE_ACTIVE
        t1["Axis position actual value.Actual value (1 um)"].raw = -12345
        t1["Spool position actual value.Actual value (16384 is 100 %)"].raw = 4096
        assert bytes(t1.data) == p.pack_tpdo1(p.STATE_ACTIVE, -12345e-6, 0.25)
        t2["Pressure actual value.Pressure A (1 kPa)"].raw = 12500
        t2["Pressure actual value.Pressure B (1 kPa)"].raw = 300
        assert bytes(t2.data) == p.pack_tpdo2(12.5e6, 0.3e6)
        r1["Control word"].raw = 3
        r1["Spool position setpoint.Setpoint (16384 is 100 %)"].raw = -8192
        assert bytes(r1.data) == p.pack_rpdo1(3, -0.5)
    finally:
        bus.shutdown()


def test_cia408_process_values_are_records_and_names_have_no_equals_sign():
    od = canopen.import_od(str(DATA_DIR / EDS_NAME), node_id=1)
    for idx in (0x6300, 0x6301, 0x6381, 0x6500, 0x6501, 0x6601):
        assert isinstance(od[idx], canopen.objectdictionary.ODRecord), hex(idx)
        assert od[idx][0].default == len(od[idx]) - 1
    assert od[0x1005].default == p.SYNC_ID and od[0x1014].default == p.EMCY_BASE + 1
    # No heartbeat consumer: the master produces no heartbeat on the bus.
    assert od[0x1016][1].default == 0
    for line in (DATA_DIR / EDS_NAME).read_text().splitlines():
        if line.startswith("ParameterName="):
            assert "=" not in line.partition("=")[2], line


def test_an_independent_eds_parser_reads_the_mapping():
    """canopen-monitor's own CiA 306 parser (not canopen's): every mapped
    object resolves to a PDO-mappable entry of the right size."""
    from canopen_monitor.parse import eds as eds_mod

    eds = eds_mod.load_eds_file(str(DATA_DIR / EDS_NAME))
    for mapping, frame in ((0x1600, p.RPDO1), (0x1A00, p.TPDO1), (0x1A01, p.TPDO2)):
        subs = eds[mapping].sub_indices
        entries = [
            int(str(subs[i].default_value), 16) for i in range(1, int(subs[0].default_value) + 1)
        ]
        assert sum(e & 0xFF for e in entries) == 8 * frame.size
        for e in entries:
            target = eds[e >> 16]
            sub = target.sub_indices[(e >> 8) & 0xFF] if target.sub_indices else target
            assert str(sub.pdo_mapping) == "1", hex(e)


def test_dbc_names_nmt_heartbeat_and_emcy_with_their_value_tables():
    db = cantools.database.load_file(str(DATA_DIR / DBC_NAME))
    assert db.decode_message(p.NMT_ID, bytes([p.NMT_STOP, 2])) == {"Command": "Stop", "NodeId": 2}
    hb = db.decode_message(p.HEARTBEAT_BASE + 3, bytes([p.NMT_OPERATIONAL]))
    assert hb == {"NmtState": "OPERATIONAL"}
    emcy = db.decode_message(p.EMCY_BASE + 1, p.EMCY_OVER_PRESSURE.to_bytes(2, "little") + bytes(6))
    assert emcy["ErrorCode"] == "OverPressure"
    sw = db.decode_message(
        p.TPDO1_BASE + 1, p.pack_tpdo1(p.STATE_HOLD | p.SW_SETPOINT_TIMEOUT, 0, 0)
    )
    assert sw["DeviceState"] == "HOLD" and sw["SetpointTimeout"] == 1
    assert db.get_message_by_name("SYNC").frame_id == p.SYNC_ID
