"""policies: everything that maps observations to actions.

The paper's Q-networks (`networks`), the camera-frame pipeline (`observation`), the frame-once
replay buffer (`replay`), the DQN agent (`agent`), its configs and presets (`presets`) and
checkpoints with metadata (`checkpoint`).
"""

from policies.agent import DQNAgent, linear_epsilon
from policies.checkpoint import (
    Checkpoint,
    CheckpointMetadata,
    code_version,
    load_checkpoint,
    load_replay,
    load_training_state,
    save_checkpoint,
    save_replay,
    save_training_state,
)
from policies.errors import (
    CheckpointError,
    ConfigError,
    NonFiniteError,
    ObservationError,
    PolicyError,
    ReplayError,
    UnknownNetworkError,
    UnknownPresetError,
)
from policies.networks import QNetwork, get_network, list_networks, register_network
from policies.observation import (
    OBSERVATION_SPEC,
    FrameStack,
    Observation,
    ObservationBatch,
    ObservationSpec,
    preprocess_frame,
)
from policies.presets import AgentConfig, get_preset, list_presets, register_preset
from policies.replay import Batch, ReplayBuffer

__all__ = [
    "OBSERVATION_SPEC", "AgentConfig", "Batch", "Checkpoint", "CheckpointError", "CheckpointMetadata",
    "ConfigError", "DQNAgent", "FrameStack", "NonFiniteError", "Observation", "ObservationBatch", "ObservationError",
    "ObservationSpec",
    "PolicyError", "QNetwork", "ReplayBuffer", "ReplayError", "UnknownNetworkError", "UnknownPresetError",
    "code_version", "get_network", "get_preset", "linear_epsilon", "list_networks", "list_presets",
    "load_checkpoint", "load_replay", "load_training_state", "preprocess_frame", "register_network",
    "register_preset", "save_checkpoint", "save_replay", "save_training_state",
]
