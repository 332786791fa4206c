"""Control tables: addresses, sizes, defaults and encodings as the vendor manuals give them."""

from __future__ import annotations

import pytest
from hypothesis import given, strategies as st

from armctl.drivers import tables as driver_tables
from armctl.sim import motors
from armctl.sim.tables import (
    TABLES,
    Access,
    Area,
    Encoding,
    Reg,
    decode_value,
    encode_value,
    table,
)

# (model, register, address, size, area, access) straight from the e-Manual / Feetech memory tables.
MANUAL = [
    ("xl430-w250", Reg.MODEL_NUMBER, 0, 2, Area.EEPROM, Access.R),
    ("xl430-w250", Reg.ID, 7, 1, Area.EEPROM, Access.RW),
    ("xl430-w250", Reg.BAUD_RATE, 8, 1, Area.EEPROM, Access.RW),
    ("xl430-w250", Reg.RETURN_DELAY_TIME, 9, 1, Area.EEPROM, Access.RW),
    ("xl430-w250", Reg.DRIVE_MODE, 10, 1, Area.EEPROM, Access.RW),
    ("xl430-w250", Reg.OPERATING_MODE, 11, 1, Area.EEPROM, Access.RW),
    ("xl430-w250", Reg.HOMING_OFFSET, 20, 4, Area.EEPROM, Access.RW),
    ("xl430-w250", Reg.MAX_POSITION_LIMIT, 48, 4, Area.EEPROM, Access.RW),
    ("xl430-w250", Reg.MIN_POSITION_LIMIT, 52, 4, Area.EEPROM, Access.RW),
    ("xl430-w250", Reg.TORQUE_ENABLE, 64, 1, Area.RAM, Access.RW),
    ("xl430-w250", Reg.STATUS_RETURN_LEVEL, 68, 1, Area.RAM, Access.RW),
    ("xl430-w250", Reg.HARDWARE_ERROR_STATUS, 70, 1, Area.RAM, Access.R),
    ("xl430-w250", Reg.POSITION_D_GAIN, 80, 2, Area.RAM, Access.RW),
    ("xl430-w250", Reg.POSITION_I_GAIN, 82, 2, Area.RAM, Access.RW),
    ("xl430-w250", Reg.POSITION_P_GAIN, 84, 2, Area.RAM, Access.RW),
    ("xl430-w250", Reg.PROFILE_ACCELERATION, 108, 4, Area.RAM, Access.RW),
    ("xl430-w250", Reg.PROFILE_VELOCITY, 112, 4, Area.RAM, Access.RW),
    ("xl430-w250", Reg.GOAL_POSITION, 116, 4, Area.RAM, Access.RW),
    ("xl430-w250", Reg.MOVING, 122, 1, Area.RAM, Access.R),
    ("xl430-w250", Reg.PRESENT_LOAD, 126, 2, Area.RAM, Access.R),
    ("xl430-w250", Reg.PRESENT_VELOCITY, 128, 4, Area.RAM, Access.R),
    ("xl430-w250", Reg.PRESENT_POSITION, 132, 4, Area.RAM, Access.R),
    ("xl430-w250", Reg.PRESENT_INPUT_VOLTAGE, 144, 2, Area.RAM, Access.R),
    ("xl430-w250", Reg.PRESENT_TEMPERATURE, 146, 1, Area.RAM, Access.R),
    ("xm430-w350", Reg.CURRENT_LIMIT, 38, 2, Area.EEPROM, Access.RW),
    ("xm430-w350", Reg.GOAL_CURRENT, 102, 2, Area.RAM, Access.RW),
    ("xm430-w350", Reg.PRESENT_CURRENT, 126, 2, Area.RAM, Access.R),
    ("xl330-m288", Reg.PRESENT_CURRENT, 126, 2, Area.RAM, Access.R),
    ("sts3215", Reg.MODEL_NUMBER, 3, 2, Area.EEPROM, Access.R),
    ("sts3215", Reg.ID, 5, 1, Area.EEPROM, Access.RW),
    ("sts3215", Reg.BAUD_RATE, 6, 1, Area.EEPROM, Access.RW),
    ("sts3215", Reg.RETURN_DELAY_TIME, 7, 1, Area.EEPROM, Access.RW),
    ("sts3215", Reg.STATUS_RETURN_LEVEL, 8, 1, Area.EEPROM, Access.RW),
    ("sts3215", Reg.MIN_POSITION_LIMIT, 9, 2, Area.EEPROM, Access.RW),
    ("sts3215", Reg.MAX_POSITION_LIMIT, 11, 2, Area.EEPROM, Access.RW),
    ("sts3215", Reg.POSITION_P_GAIN, 21, 1, Area.EEPROM, Access.RW),
    ("sts3215", Reg.POSITION_D_GAIN, 22, 1, Area.EEPROM, Access.RW),
    ("sts3215", Reg.POSITION_I_GAIN, 23, 1, Area.EEPROM, Access.RW),
    ("sts3215", Reg.HOMING_OFFSET, 31, 2, Area.EEPROM, Access.RW),
    ("sts3215", Reg.OPERATING_MODE, 33, 1, Area.EEPROM, Access.RW),
    ("sts3215", Reg.TORQUE_ENABLE, 40, 1, Area.RAM, Access.RW),
    ("sts3215", Reg.ACCELERATION, 41, 1, Area.RAM, Access.RW),
    ("sts3215", Reg.GOAL_POSITION, 42, 2, Area.RAM, Access.RW),
    ("sts3215", Reg.GOAL_TIME, 44, 2, Area.RAM, Access.RW),
    ("sts3215", Reg.GOAL_SPEED, 46, 2, Area.RAM, Access.RW),
    ("sts3215", Reg.TORQUE_LIMIT, 48, 2, Area.RAM, Access.RW),
    ("sts3215", Reg.LOCK, 55, 1, Area.RAM, Access.RW),
    ("sts3215", Reg.PRESENT_POSITION, 56, 2, Area.RAM, Access.R),
    ("sts3215", Reg.PRESENT_VELOCITY, 58, 2, Area.RAM, Access.R),
    ("sts3215", Reg.PRESENT_LOAD, 60, 2, Area.RAM, Access.R),
    ("sts3215", Reg.PRESENT_INPUT_VOLTAGE, 62, 1, Area.RAM, Access.R),
    ("sts3215", Reg.PRESENT_TEMPERATURE, 63, 1, Area.RAM, Access.R),
    ("sts3215", Reg.HARDWARE_ERROR_STATUS, 65, 1, Area.RAM, Access.R),
    ("sts3215", Reg.MOVING, 66, 1, Area.RAM, Access.R),
    ("sts3215", Reg.PRESENT_CURRENT, 69, 2, Area.RAM, Access.R),
    ("scs0009", Reg.LOCK, 48, 1, Area.RAM, Access.RW),
    ("scs0009", Reg.GOAL_POSITION, 42, 2, Area.RAM, Access.RW),
    ("scs0009", Reg.PRESENT_POSITION, 56, 2, Area.RAM, Access.R),
]


@pytest.mark.parametrize("model,reg,address,size,area,access", MANUAL)
def test_register_layout_matches_the_manual(model, reg, address, size, area, access):
    spec = table(model).spec(reg)
    assert (spec.address, spec.size, spec.area, spec.access) == (address, size, area, access)


@pytest.mark.parametrize(
    "model,image",
    [
        ("xl430-w250", bytes([0x24, 0x04])),  # 1060, little-endian at 0
        ("xl330-m288", bytes([0xB0, 0x04])),  # 1200
        ("xm430-w350", bytes([0xFC, 0x03])),  # 1020
    ],
)
def test_dynamixel_model_number_in_the_factory_image(model, image):
    assert bytes(table(model).defaults()[0:2]) == image


@pytest.mark.parametrize(
    "model,image",
    [
        ("sts3215", bytes([0x09, 0x03])),  # 777, little-endian at 3
        ("sts3250", bytes([0x09, 0x0B])),  # 2825
        ("scs0009", bytes([0x05, 0x04])),  # 1284, big-endian: SCS series
    ],
)
def test_feetech_model_number_in_the_factory_image(model, image):
    assert bytes(table(model).defaults()[3:5]) == image


def test_factory_defaults_that_matter_on_a_new_servo():
    xl = table("xl430-w250")
    assert xl.defaults()[xl.spec(Reg.ID).address] == 1
    assert xl.default_baud == 57_600  # X series ship at 57600
    assert xl.spec(Reg.RETURN_DELAY_TIME).default == 250  # 500 µs
    assert xl.spec(Reg.OPERATING_MODE).default == 3
    sts = table("sts3215")
    assert sts.default_baud == 1_000_000
    assert sts.spec(Reg.MAX_POSITION_LIMIT).default == 4095
    assert table("scs0009").spec(Reg.MAX_POSITION_LIMIT).default == 1023


def test_baud_rate_register_values():
    assert [table("xl430-w250").baud_of(v) for v in range(4)] == [9_600, 57_600, 115_200, 1_000_000]
    assert [table("sts3215").baud_of(v) for v in range(8)] == [
        1_000_000, 500_000, 250_000, 128_000, 115_200, 76_800, 57_600, 38_400]
    assert table("sts3215").baud_value(57_600) == 6
    with pytest.raises(ValueError, match="cannot run at 12345"):
        table("sts3215").baud_value(12345)


def test_feetech_sign_magnitude_examples():
    sts = table("sts3215")
    assert sts.pack(Reg.HOMING_OFFSET, -100) == bytes([0x64, 0x08])  # 0x0864: bit 11 is the sign
    assert sts.unpack(Reg.HOMING_OFFSET, bytes([0x64, 0x08])) == -100
    assert sts.pack(Reg.PRESENT_POSITION, -1) == bytes([0x01, 0x80])  # bit 15
    assert sts.unpack(Reg.PRESENT_LOAD, bytes([0x05, 0x04])) == -5  # bit 10
    assert table("scs0009").pack(Reg.GOAL_POSITION, 512) == bytes([0x02, 0x00])  # big-endian


def test_dynamixel_twos_complement():
    xl = table("xl430-w250")
    assert xl.pack(Reg.HOMING_OFFSET, -1) == b"\xff\xff\xff\xff"
    assert xl.unpack(Reg.PRESENT_VELOCITY, b"\xfe\xff\xff\xff") == -2


def test_value_out_of_range_is_refused_not_wrapped():
    with pytest.raises(ValueError, match="does not fit"):
        table("sts3215").pack(Reg.HOMING_OFFSET, 2048)  # magnitude needs bit 11
    with pytest.raises(ValueError, match="does not fit"):
        encode_value(256, 1, Encoding.UNSIGNED)


@given(st.sampled_from(sorted(TABLES)), st.data())
def test_every_register_round_trips(model, data):
    t = table(model)
    spec = data.draw(st.sampled_from(list(t.registers.values())))
    lo, hi = spec.value_range()
    v = data.draw(st.integers(lo, hi))
    assert t.unpack(spec.reg, t.pack(spec.reg, v)) == v
    assert decode_value(spec.to_raw(v), spec.size, spec.encoding, spec.sign_bit) == v


def test_unknown_model_lists_the_known_ones():
    with pytest.raises(KeyError, match="known: .*sts3215"):
        table("ax12")
    with pytest.raises(KeyError, match="sts3215 has no register PROFILE_VELOCITY"):
        table("sts3215").spec(Reg.PROFILE_VELOCITY)


def test_every_firmware_motor_has_a_table_of_its_vendor():
    for key, spec in motors.MOTORS.items():
        assert table(key).vendor.value == spec.vendor
        assert table(key).ticks_per_turn == pytest.approx(spec.ticks_per_turn)


# ------------------------------------------------------------------ issue 12: Dynamixel tables to their last address
def test_dynamixel_defaults_and_registers_the_emanual_pages_list():
    """e-Manual XL330-M288 / XL430-W250 / XM430-W350 control tables."""
    xl330, xl430, xm430 = table("xl330-m288"), table("xl430-w250"), table("xm430-w350")
    assert xl330.spec(Reg.SHUTDOWN).default == 53  # input voltage | overheating | electrical shock | overload
    assert xl430.spec(Reg.SHUTDOWN).default == 52
    slope = xl330.spec(Reg.PWM_SLOPE)
    assert (slope.address, slope.size, slope.area, slope.default, slope.valid) == (62, 1, Area.EEPROM, 140, (1, 255))
    assert Reg.PWM_SLOPE not in xl430
    watchdog = xl430.spec(Reg.BUS_WATCHDOG)
    assert (watchdog.address, watchdog.encoding, watchdog.valid) == (98, Encoding.TWOS_COMPLEMENT, (0, 127))
    assert xl430.spec(Reg.RETURN_DELAY_TIME).valid == (0, 254)
    assert xl430.spec(Reg.HOMING_OFFSET).valid == (-1_044_479, 1_044_479)
    assert xl330.spec(Reg.MAX_VOLTAGE_LIMIT).valid == (31, 70) and xl430.spec(Reg.MAX_VOLTAGE_LIMIT).valid == (60, 140)


@pytest.mark.parametrize("model,pairs,last", [("xl330-m288", 20, 227), ("xl430-w250", 56, 661),
                                              ("xm430-w350", 56, 661)])
def test_indirect_address_and_data_with_their_defaults_up_to_the_last_address(model, pairs, last):
    """Indirect Address n at 168 + 2(n-1) (29..56 from 578) defaults to the address of Indirect Data n."""
    t = table(model)
    image = t.defaults()
    for n in range(1, pairs + 1):
        addr, data = t.spec(Reg[f"INDIRECT_ADDRESS_{n}"]), t.spec(Reg[f"INDIRECT_DATA_{n}"])
        assert addr.address == (168 + 2 * (n - 1) if n <= 28 else 578 + 2 * (n - 29))
        assert int.from_bytes(image[addr.address : addr.end], "little") == data.address
        assert addr.valid == (64, last) and data.size == 1 and data.access is Access.RW
    assert t.size == last + 1 and t.at(last).reg is Reg[f"INDIRECT_DATA_{pairs}"]
    assert len([r for r in t.registers if r.name.startswith("INDIRECT_DATA_")]) == pairs


@given(st.sampled_from(sorted(driver_tables.ALL_MODELS)), st.data())
def test_the_drivers_block_decoder_reads_every_register_as_the_emulator_wrote_it(key, data):
    """drivers.tables.field_of (what the drivers decode every reply with) against the emulator's own
    table: a value packed by sim.tables at its address inside a longer block decodes to the same value,
    for every register of every model the drivers know, signs included."""
    m = driver_tables.ALL_MODELS[key]
    reg = data.draw(st.sampled_from(sorted(m.registers, key=lambda r: r.value)))
    r = m.registers[reg]
    t = table(key)
    spec = next(s for s in t.registers.values() if s.address == r.address and s.size == r.size)
    lo, hi = spec.value_range()
    v = data.draw(st.integers(lo, hi))
    before, after = data.draw(st.binary(max_size=4)), data.draw(st.binary(max_size=4))
    block = before + t.pack(spec.reg, v) + after
    assert driver_tables.field_of(m, reg, r.address - len(before), block) == v
    with pytest.raises(ValueError, match="not inside the block"):
        driver_tables.field_of(m, reg, r.address - len(before), block[: len(before) + r.size - 1])
