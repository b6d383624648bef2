"""What the files and the command line must refuse: altered or out-of-range checkpoint metadata, a run
config that is not one, a URDF joint that rotates about nothing, numbers JSON cannot hold, flags that do
nothing. Each refusal names the file or flag, says what to do, and leaves the files on disk as they were."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shutil
import struct
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import torch

from policies.agent import DQNAgent
from policies.checkpoint import (
    FORMAT_VERSION,
    POLICY_FORMAT,
    CheckpointMetadata,
    checksum,
    load_checkpoint,
    load_training_state,
    read_training_metadata,
    save_checkpoint,
    save_training_state,
    upgrade_checkpoint,
)
from policies.errors import CheckpointError
from policies.networks import get_network
from policies.presets import AgentConfig
from policies.runtime import RuntimeConfig
from reach_stack.cli import main
from reach_stack.errors import ReachError
from reach_stack.policy_files import pretrained_path
from reach_stack.runs import RunFolder
from robots.catalogue import get_robot
from robots.errors import RobotConfigError
from robots.kinematics import Kinematics
from robots.urdf import write_urdf
from robots.user_robot import load_user_robot

RUNTIME = RuntimeConfig(threads=1, precision="fp32")
"""How the agents of these tests compute."""

torch.set_num_threads(1)

SHIPPED = ["puma560", "rv6sl"]
META = CheckpointMetadata(robot="puma560", action_set="fine", n_actions=12, network="drl1", preset="fast",
                          env_steps=5000, extra={"seed": 0, "success_threshold_m": 0.02, "targets": "random"})
TINY = AgentConfig(replay_capacity=300, learning_starts=16, batch_size=8)
THRESHOLD = b"G" + struct.pack(">d", 0.02)  # a pickled float: BINFLOAT opcode, 8 bytes big-endian


def _pickled_str(text: str) -> bytes:
    """`text` as pickle writes a str: the BINUNICODE opcode, its 4-byte little-endian length, its bytes."""
    data = text.encode()
    return b"X" + struct.pack("<I", len(data)) + data


def _flip(path: Path, needle: bytes, offset: int, bit: int) -> None:
    """Flip one bit of the one occurrence of `needle` in the file."""
    data = bytearray(path.read_bytes())
    at = data.find(needle)
    assert at >= 0 and data.find(needle, at + 1) == -1, "the needle must occur exactly once"
    data[at + offset] ^= 1 << bit
    path.write_bytes(bytes(data))


def _raw(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _snapshot(folder: Path) -> dict[str, bytes | None]:
    """Every file's bytes and every folder (None) under `folder`."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None) for p in folder.rglob("*")}


# -- checkpoints: metadata under the checksum ----------------------------------------------------------

@pytest.mark.parametrize("robot", SHIPPED)
def test_the_shipped_policies_are_in_the_current_format_and_load_without_a_warning(robot, caplog) -> None:
    path = pretrained_path(robot)
    assert _raw(path)["format_version"] == FORMAT_VERSION == 2
    with caplog.at_level(logging.WARNING, logger="policies.checkpoint"):
        checkpoint = load_checkpoint(path, expect={"robot": robot})
    assert not caplog.records
    assert checkpoint.metadata.extra["success_threshold_m"] == 0.02
    checkpoint.build_network()


def test_a_bit_flip_in_the_shipped_success_threshold_is_refused_as_altered(tmp_path: Path) -> None:
    path = tmp_path / "puma560.pt"
    shutil.copy(pretrained_path("puma560"), path)
    _flip(path, THRESHOLD, offset=2, bit=3)  # the top mantissa bit: 2 cm -> 2.78 cm, inside every range
    assert _raw(path)["metadata"]["extra"]["success_threshold_m"] == pytest.approx(0.0278, abs=1e-4)
    with pytest.raises(CheckpointError, match=r"puma560\.pt was altered: .* metadata and weights .*intact copy"):
        load_checkpoint(path)


def test_a_bit_flip_in_the_shipped_action_set_name_is_refused_as_altered(tmp_path: Path) -> None:
    path = tmp_path / "puma560.pt"
    shutil.copy(pretrained_path("puma560"), path)
    name = _raw(path)["metadata"]["action_set"]
    _flip(path, _pickled_str(name), offset=5, bit=1)  # the name's first letter: 'f' (0x66) -> 'd' (0x64)
    assert _raw(path)["metadata"]["action_set"] == chr(ord(name[0]) ^ 2) + name[1:]
    with pytest.raises(CheckpointError, match=r"puma560\.pt was altered"):
        load_checkpoint(path)


def test_a_bit_flip_in_training_state_metadata_is_refused_as_altered(tmp_path: Path) -> None:
    agent = DQNAgent(TINY, 12, seed=0, runtime=RUNTIME)
    path = save_training_state(tmp_path / "training.pt", agent, META)
    assert read_training_metadata(path) == META
    _flip(path, THRESHOLD, offset=2, bit=3)
    with pytest.raises(CheckpointError, match=r"training\.pt was altered"):
        read_training_metadata(path)
    with pytest.raises(CheckpointError, match=r"training\.pt was altered"):
        load_training_state(path, DQNAgent(TINY, 12, seed=0, runtime=RUNTIME))


def test_a_version_1_file_is_read_with_a_warning_and_upgrades_with_bit_identical_weights(tmp_path: Path,
                                                                                        caplog) -> None:
    shipped = load_checkpoint(pretrained_path("rv6sl"))
    path = tmp_path / "old.pt"
    torch.save({"format": POLICY_FORMAT, "format_version": 1, "metadata": shipped.metadata.to_dict(),
                "weights": shipped.weights, "checksum": checksum(shipped.weights)}, path)
    with caplog.at_level(logging.WARNING, logger="policies.checkpoint"):
        assert load_checkpoint(path).metadata == shipped.metadata
    assert any("old.pt is a format version 1 file" in r.getMessage() and "not protected" in r.getMessage()
               for r in caplog.records)

    upgrade_checkpoint(path)
    raw = _raw(path)
    assert raw["format_version"] == FORMAT_VERSION
    assert set(raw["weights"]) == set(shipped.weights)
    assert all(torch.equal(raw["weights"][k], v) for k, v in shipped.weights.items())
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="policies.checkpoint"):
        assert load_checkpoint(path).metadata == shipped.metadata
    assert not caplog.records


def _v1(path: Path, metadata: dict, weights: dict | None = None) -> Path:
    weights = get_network("drl1", 12).state_dict() if weights is None else weights
    torch.save({"format": POLICY_FORMAT, "format_version": 1, "metadata": metadata, "weights": weights,
                "checksum": checksum(weights)}, path)
    return path


def _with(field: str, value) -> dict:
    data = META.to_dict()
    if field.startswith("extra."):
        data["extra"] = {**data["extra"], field.removeprefix("extra."): value}
    else:
        data[field] = value
    return data


@pytest.mark.parametrize(("field", "value"), [
    ("n_actions", 0), ("n_actions", True), ("n_actions", 12.0), ("link_scale", 1e9), ("link_scale", float("nan")),
    ("link_scale", -1.0), ("network", "drl9"), ("action_set", "fi\x00e"), ("action_set", ""), ("robot", ""),
    ("robot", "../../etc"), ("preset", 3), ("env_steps", -1), ("code_version", "v" * 100),
    ("observation", {"frames": 4, "height": 85, "width": 84, "dtype": "uint8", "color": "gray"}),
    ("observation", {"frames": 4, "height": 84, "width": 84, "dtype": "uint8", "color": "gray", "joints": -3}),
    ("extra.success_threshold_m", 27.8), ("extra.success_threshold_m", -0.02), ("extra.success_threshold_m", 0.0),
    ("extra.success_threshold_m", float("inf")), ("extra.success_threshold_m", "0.02"),
    ("extra.ema_decay", 1.0), ("extra.wall_s", float("nan")), ("extra.averaged_from", [{"env_steps": 1}]),
])
def test_metadata_out_of_range_is_refused_naming_the_file_and_field(tmp_path: Path, field: str, value) -> None:
    path = _v1(tmp_path / "policy.pt", _with(field, value))
    before = path.read_bytes()
    with pytest.raises(CheckpointError, match=rf"policy\.pt: metadata field '{field}' is .*expected .*intact copy"):
        load_checkpoint(path)
    assert path.read_bytes() == before


def test_unknown_and_missing_metadata_fields_are_refused(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r"policy\.pt: .*unknown fields \['colour'\]"):
        load_checkpoint(_v1(tmp_path / "policy.pt", {**META.to_dict(), "colour": "red"}))
    data = META.to_dict()
    del data["network"]
    with pytest.raises(CheckpointError, match=r"policy\.pt: .*incomplete"):
        load_checkpoint(_v1(tmp_path / "policy.pt", data))


def test_weights_that_do_not_fit_the_metadata_are_a_checkpoint_error(tmp_path: Path) -> None:
    path = _v1(tmp_path / "policy.pt", _with("n_actions", 11))  # in range, but the weights have 12 outputs
    with pytest.raises(CheckpointError, match="do not fit a drl1 network with n_actions=11"):
        load_checkpoint(path).build_network()


def test_metadata_out_of_range_is_never_written(tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "policy.pt", get_network("drl1", 12).state_dict(), META)
    before = path.read_bytes()
    bad = dataclasses.replace(META, extra={**META.extra, "success_threshold_m": -1.0})
    with pytest.raises(CheckpointError, match=r"cannot write .*policy\.pt: metadata field 'extra.success_threshold_m'"):
        save_checkpoint(path, get_network("drl1", 12).state_dict(), bad)
    assert path.read_bytes() == before
    with pytest.raises(CheckpointError, match="n_actions"):
        save_training_state(tmp_path / "training.pt", DQNAgent(TINY, 12, seed=0, runtime=RUNTIME),
                            dataclasses.replace(META, n_actions=0))
    assert not (tmp_path / "training.pt").exists()


def test_a_file_holding_python_objects_is_refused_without_suggesting_weights_only_false(tmp_path: Path) -> None:
    path = tmp_path / "object.pt"
    torch.save({"format": POLICY_FORMAT, "payload": argparse.Namespace(weights={})}, path)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    message = str(info.value)
    assert "object.pt" in message and "python objects other than tensors" in message
    assert "argparse.Namespace" in message
    assert "do not load it with torch.load(weights_only=False) unless you trust" in message
    assert "can still be loaded" not in message and "\x1b" not in message  # torch's advice is not passed on


# -- run folders --------------------------------------------------------------------------------------

def _run_folder(tmp_path: Path, config_text: str) -> Path:
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "state").mkdir()
    (out / "metrics.csv").write_text("step,epoch\n500,1\n")
    (out / "config.json").write_text(config_text)
    return out


VALID_TRAIN = {"robot": "puma560", "targets": "fixed", "steps": 300}


@pytest.mark.parametrize(("config_text", "problem"), [
    ("", "it is empty"),
    ("{not json", "it is not JSON"),
    ('{"train": {"steps": NaN}, "agent": {}}', "it is not JSON .*NaN is not a JSON number"),
    ("[1, 2]", "it holds a JSON list, not an object"),
    ('{"name": "a config of another program"}', 'its "train" section is missing'),
    (json.dumps({"train": [], "agent": {}}), 'its "train" section is a JSON list, not an object'),
    (json.dumps({"train": {**VALID_TRAIN, "colour": "red"}, "agent": {}}), "does not know: colour"),
    (json.dumps({"train": {**VALID_TRAIN, "steps": "many"}, "agent": {}}), "steps = 'many', expected int"),
    (json.dumps({"train": {**VALID_TRAIN, "seed": None}, "agent": {}}), "seed = None, expected int"),
    (json.dumps({"train": {**VALID_TRAIN, "eval_episodes": 0}, "agent": {}}),
     "is not valid: --eval-episodes must be a positive integer"),
    (json.dumps({"train": VALID_TRAIN}), 'its "agent" section is missing'),
    (json.dumps({"train": VALID_TRAIN, "agent": {"gamma": 2.0}}), "gamma = 2.0 is invalid"),
    (json.dumps({"train": VALID_TRAIN, "agent": {"update_mode": "sometimes"}}), "update_mode = 'sometimes'"),
])
@pytest.mark.parametrize("steps", [["--steps", "400"], []], ids=["steps", "stored-steps"])
def test_resume_refuses_a_bad_config_json_and_changes_nothing(tmp_path: Path, capsys, config_text: str,
                                                              problem: str, steps: list[str]) -> None:
    out = _run_folder(tmp_path, config_text)
    before = _snapshot(out)
    assert main(["train", "--out", str(out), "--resume", "--no-progress", *steps]) == 1
    err = capsys.readouterr().err
    assert f"cannot resume from {out / 'config.json'}: " in err
    assert problem.split(" .*")[0] in err and all(part in err for part in problem.split(" .*"))
    assert f"nothing in {out} was changed" in err and "--out" in err
    assert "Traceback" not in err
    assert _snapshot(out) == before


def test_config_json_refuses_non_finite_numbers_and_other_json_writes_them_as_null(tmp_path: Path) -> None:
    run = RunFolder(tmp_path)
    with pytest.raises(ReachError, match=r"config\.json: agent\.lr = inf is not a finite number"):
        run.write_config({"train": {"steps": 3}, "agent": {"lr": float("inf")}})
    with pytest.raises(ReachError, match=r"metadata\.curve\.1 = nan"):
        run.write_config({"metadata": {"curve": [1.0, float("nan")]}})
    assert not run.config_path.exists()

    def strict(text: str) -> object:
        return json.loads(text, parse_constant=lambda token: pytest.fail(f"{token} written to JSON"))

    run.write_json("eval_summary.json", {"mean": float("nan"), "rows": [1.5, float("-inf")]})
    assert strict((tmp_path / "eval_summary.json").read_text()) == {"mean": None, "rows": [1.5, None]}


@pytest.mark.parametrize("value", ["inf", "-inf", "nan", "1e999", "Infinity"])
def test_set_refuses_a_non_finite_number(value: str) -> None:
    from reach_stack.cli_args import parse_agent_overrides

    with pytest.raises(ReachError, match=r"--set lr.*finite"):
        parse_agent_overrides([f"lr={value}"])
    assert parse_agent_overrides(["lr=1e-4"]) == {"lr": 1e-4}


# -- user robots --------------------------------------------------------------------------------------

def _user_robot(tmp_path: Path, axes: dict[str, str] | None = None,
                policy: str = '["joint1", "joint2", "joint3"]') -> Path:
    urdf = write_urdf(get_robot("rv6sl"), tmp_path / "arm.urdf")
    tree = ET.parse(urdf)
    for joint in tree.getroot().findall("joint"):
        if joint.get("name") in (axes or {}):
            joint.find("axis").set("xyz", axes[joint.get("name")])
    tree.write(urdf)
    config = tmp_path / "arm.toml"
    config.write_text(f'urdf = "arm.urdf"\nee_link = "ee"\npolicy_joints = {policy}\n')
    return config


@pytest.mark.parametrize(("xyz", "problem"), [
    ("0 0 0", "the axis is zero"), ("0 0 1e-9", "the axis is zero"),
    ("0 0", "three finite numbers"), ("0 0 nan", "three finite numbers"), ("a b c", "three finite numbers"),
])
def test_a_urdf_joint_axis_that_is_no_direction_is_refused_naming_the_file_and_joint(tmp_path: Path, xyz: str,
                                                                                    problem: str) -> None:
    config = _user_robot(tmp_path, {"joint2": xyz})
    with pytest.raises(RobotConfigError, match=rf"arm\.urdf, joint 'joint2' <axis xyz='{xyz}'>: .*{problem}"):
        load_user_robot(config)


def test_a_non_unit_urdf_axis_is_normalised_like_a_unit_one(tmp_path: Path) -> None:
    unit = load_user_robot(_user_robot(tmp_path / "unit"))
    long = load_user_robot(_user_robot(tmp_path / "long", {f"joint{i}": "0 0 2.5" for i in range(1, 7)}))
    kin_unit, kin_long = Kinematics(unit), Kinematics(long)
    for q in np.random.default_rng(0).uniform(unit.lower, unit.upper, size=(10, 6)):
        pose = kin_long.fk_pose(q)
        np.testing.assert_allclose(pose, kin_unit.fk_pose(q), atol=1e-12)
        np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-12)


def test_policy_joints_named_twice_are_refused(tmp_path: Path) -> None:
    config = _user_robot(tmp_path, policy='["joint1", "joint2", "joint1"]')
    with pytest.raises(RobotConfigError, match=r"arm\.toml: policy_joints names 'joint1' more than once"):
        load_user_robot(config)


# -- command line -------------------------------------------------------------------------------------

def test_fk_reads_negative_numbers_with_exponents_and_refuses_angles_outside_the_limits(capsys) -> None:
    assert main(["robots", "fk", "puma560", "--q", "-1e308", "0", "0", "0", "0", "0"]) == 1
    err = capsys.readouterr().err
    assert "--q: joint 'joint1' = -1e+308 deg is outside its limits [-160.000, 160.000] deg" in err

    assert main(["robots", "fk", "puma560", "--json", "--q", "-1", "2", "-1e1", "0", "-.5", "0"]) == 0
    position = json.loads(capsys.readouterr().out)["position_m"]
    expected = Kinematics(get_robot("puma560")).fk_position(np.deg2rad([-1, 2, -10, 0, -0.5, 0]))
    np.testing.assert_allclose(position, expected, atol=1e-12)


def test_ik_reads_negative_numbers_with_exponents(capsys) -> None:
    target = Kinematics(get_robot("puma560")).fk_position(np.deg2rad([-10, 20, -5, 0, 0, 0]))
    argv = ["robots", "ik", "puma560", "--json", "--target", *(f"{v:e}" for v in target),
            "--q0", "-1e1", "0", "0", "0", "0", "0"]
    assert any(arg.startswith("-") and "e" in arg for arg in argv[5:8])  # a negative number with an exponent
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["success"] is True


def test_deploy_refuses_mock_without_the_can_backend(tmp_path: Path, capsys) -> None:
    out = tmp_path / "deploy"
    assert main(["deploy", "--policy", "pretrained", "--robot", "puma560", "--backend", "sim", "--mock",
                 "--episodes", "1", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "--mock simulates the motors of a CAN arm" in err and "drop --mock" in err
    assert not out.exists()
