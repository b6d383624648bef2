"""MIT codec: round trips within one quantisation step, clamping (never wrapping), FrameError only."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal.can.codec import Feedback, MotorCommand, Special, get_codec, list_codecs, register_codec
from hal.can.errors import FrameError, MotorModelError, UnknownCodecError
from hal.can.mit import MitCodec, quantisation_step
from hal.can.motor_models import (
    MotorModel,
    get_model,
    list_models,
    load_models_file,
    model_from_dict,
)
from hal.errors import InvalidCommandError

MODELS = [get_model(n) for n in list_models()]
FIELDS = {"p": 16, "v": 12, "kp": 12, "kd": 12, "t": 12}


def _in_range(model: MotorModel, key: str) -> st.SearchStrategy[float]:
    lo, hi = model.range_of(key)
    return st.floats(lo, hi, allow_nan=False)


@st.composite
def model_and_command(draw: st.DrawFn) -> tuple[MotorModel, MotorCommand]:
    model = draw(st.sampled_from(MODELS))
    values = [draw(_in_range(model, k)) for k in FIELDS]
    return model, MotorCommand(*values)


def _step(model: MotorModel, key: str) -> float:
    return quantisation_step(*model.range_of(key), FIELDS[key])


@settings(max_examples=300, deadline=None)
@given(model_and_command())
def test_command_round_trip_is_within_half_a_quantisation_step(case: tuple[MotorModel, MotorCommand]) -> None:
    model, cmd = case
    codec = get_codec("mit", model)
    encoded = codec.encode_command(cmd)
    assert len(encoded.data) == 8 and encoded.clamped == ()
    back = codec.decode_command(encoded.data)
    pairs = zip(FIELDS, (cmd.position_rad, cmd.velocity_rad_s, cmd.kp, cmd.kd, cmd.torque_nm),
                (back.position_rad, back.velocity_rad_s, back.kp, back.kd, back.torque_nm), strict=True)
    for key, sent, got in pairs:
        assert abs(sent - got) <= _step(model, key) / 2 + 1e-9, key


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(MODELS), st.data())
def test_feedback_round_trip_is_within_half_a_step_and_keeps_the_id(model: MotorModel, data: st.DataObject) -> None:
    codec = get_codec("mit", model)
    fb = Feedback(motor_id=data.draw(st.integers(0, codec.layout.id_mask)),
                  position_rad=data.draw(_in_range(model, "p")), velocity_rad_s=data.draw(_in_range(model, "v")),
                  torque_nm=data.draw(_in_range(model, "t")), temperature_c=data.draw(st.integers(0, 120)),
                  rotor_temperature_c=40.0, enabled=True)
    back = codec.decode_feedback(codec.encode_feedback(fb))
    assert back.motor_id == fb.motor_id
    assert abs(back.position_rad - fb.position_rad) <= _step(model, "p") / 2 + 1e-9
    assert abs(back.velocity_rad_s - fb.velocity_rad_s) <= _step(model, "v") / 2 + 1e-9
    assert abs(back.torque_nm - fb.torque_nm) <= _step(model, "t") / 2 + 1e-9
    if model.feedback_layout in ("damiao", "cubemars"):
        assert back.temperature_c == fb.temperature_c
        assert back.fault is None


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(MODELS), st.sampled_from(list(FIELDS)), st.floats(1e-3, 1e6), st.booleans())
def test_out_of_range_values_clamp_to_the_nearest_end_and_are_reported(
        model: MotorModel, key: str, excess: float, above: bool) -> None:
    codec = get_codec("mit", model)
    lo, hi = model.range_of(key)
    value = hi + excess if above else lo - excess
    nominal = {"p": 0.0, "v": 0.0, "kp": lo if key != "kp" else 0.0, "kd": 0.0, "t": 0.0}
    nominal = {k: min(max(v, model.range_of(k)[0]), model.range_of(k)[1]) for k, v in nominal.items()}
    nominal[key] = value
    encoded = codec.encode_command(MotorCommand(*(nominal[k] for k in FIELDS)))
    assert encoded.clamped == (key,)
    back = codec.decode_command(encoded.data)
    got = dict(zip(FIELDS, (back.position_rad, back.velocity_rad_s, back.kp, back.kd, back.torque_nm), strict=True))
    assert math.isclose(got[key], hi if above else lo, abs_tol=1e-9)  # the end of the range, not wrapped


@settings(max_examples=2000, deadline=None)
@given(st.sampled_from(MODELS), st.binary(min_size=0, max_size=12))
def test_random_payloads_decode_or_raise_frame_error_only(model: MotorModel, payload: bytes) -> None:
    codec = get_codec("mit", model)
    for decode in (codec.decode_feedback, codec.decode_command):
        try:
            out = decode(payload)
        except FrameError:
            continue
        values = (out.position_rad, out.velocity_rad_s) if decode is codec.decode_feedback else (out.position_rad,)
        assert all(math.isfinite(v) for v in values)


def test_special_frames_are_seven_ff_and_the_code() -> None:
    codec = get_codec("mit", get_model("dm4310"))
    assert codec.special_frame(Special.ENABLE) == bytes([0xFF] * 7 + [0xFC])
    assert codec.special_frame(Special.DISABLE) == bytes([0xFF] * 7 + [0xFD])
    assert codec.special_frame(Special.SET_ZERO) == bytes([0xFF] * 7 + [0xFE])
    for kind in Special:
        assert codec.classify(codec.special_frame(kind)) is kind
    assert codec.classify(codec.encode_command(MotorCommand(0.0)).data) is None


def test_command_bit_layout_matches_the_mit_packing() -> None:
    model = MotorModel("unit", -1.0, 1.0, -1.0, 1.0, -1.0, 1.0, 0.0, 1.0, 0.0, 1.0)
    data = get_codec("mit", model).encode_command(MotorCommand(1.0, -1.0, 1.0, 0.0, 1.0)).data
    # p = 0xFFFF, v = 0x000, kp = 0xFFF, kd = 0x000, t = 0xFFF
    assert data == bytes([0xFF, 0xFF, 0x00, 0x0F, 0xFF, 0x00, 0x0F, 0xFF])


def test_damiao_feedback_carries_error_nibble_and_two_temperatures() -> None:
    codec = get_codec("mit", get_model("dm4340"))
    fb = codec.decode_feedback(bytes([0xC3, 0x80, 0x00, 0x80, 0x08, 0x00, 45, 91]))
    assert (fb.motor_id, fb.error_code, fb.temperature_c, fb.rotor_temperature_c) == (3, 0xC, 45.0, 91.0)
    assert "over-temperature" in fb.fault and fb.enabled is False
    with pytest.raises(FrameError, match="unknown error code"):
        codec.decode_feedback(bytes([0x53, 0, 0, 0, 0, 0, 0, 0]))
    with pytest.raises(FrameError, match="8"):
        codec.decode_feedback(bytes(6))


def test_cubemars_feedback_carries_temperature_and_error_byte() -> None:
    codec = get_codec("mit", get_model("ak80-9"))
    fb = codec.decode_feedback(bytes([7, 0x80, 0, 0x80, 0x08, 0, 0xF6, 2]))
    assert (fb.motor_id, fb.temperature_c, fb.error_code) == (7, -10.0, 2)
    assert "over-current" in fb.fault


def test_non_finite_commands_are_rejected_not_encoded() -> None:
    codec = get_codec("mit", get_model("dm4310"))
    with pytest.raises(InvalidCommandError, match="finite"):
        codec.encode_command(MotorCommand(float("nan")))


def test_unknown_codec_lists_the_valid_ones() -> None:
    with pytest.raises(UnknownCodecError, match="valid codecs: .*mit"):
        get_codec("cia402-typo", get_model("dm4310"))


def test_a_second_codec_registers_by_name(monkeypatch: pytest.MonkeyPatch) -> None:
    import hal.can.codec as codec_module

    class Echo(MitCodec):
        name = "echo-test"

    monkeypatch.setattr(codec_module, "_CODECS", dict(codec_module._CODECS))

    register_codec("echo-test", Echo)
    assert "echo-test" in list_codecs()
    assert isinstance(get_codec("echo-test", get_model("dm4310")), Echo)


def test_bad_motor_models_are_refused_with_the_field_named(tmp_path) -> None:
    with pytest.raises(MotorModelError, match="p_min_rad"):
        MotorModel("bad", 1.0, -1.0, -1.0, 1.0, -1.0, 1.0)
    with pytest.raises(MotorModelError, match="unknown keys"):
        model_from_dict({"name": "x", "pmax": 3})
    with pytest.raises(MotorModelError, match="feedback_layout"):
        get_codec("mit", MotorModel("odd", -1, 1, -1, 1, -1, 1, feedback_layout="nope"))
    with pytest.raises(MotorModelError, match="unknown motor model 'dm9999'.*dm4310"):
        get_model("dm9999")


def test_extra_models_load_from_a_config_file(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    import hal.can.motor_models as models_module

    monkeypatch.setattr(models_module, "_REGISTRY", dict(models_module._REGISTRY))
    path = tmp_path / "models.json"
    path.write_text('{"motor_models": [{"name": "rs03-test", "p_min_rad": -12.57, "p_max_rad": 12.57, '
                    '"v_min_rad_s": -20, "v_max_rad_s": 20, "t_min_nm": -60, "t_max_nm": 60}]}')
    models = load_models_file(path)
    assert get_model("rs03-test") == models["rs03-test"]
    assert models["rs03-test"].range_of("t") == (-60, 60)
    with pytest.raises(MotorModelError, match="does not exist"):
        load_models_file(tmp_path / "missing.json")
