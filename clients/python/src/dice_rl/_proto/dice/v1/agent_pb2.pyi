from dice_rl._proto.dice.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ActMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ACT_MODE_UNSPECIFIED: _ClassVar[ActMode]
    ACT_MODE_PRIOR_ONLY: _ClassVar[ActMode]
    ACT_MODE_RESIDUAL: _ClassVar[ActMode]
    ACT_MODE_BEST_OF_N: _ClassVar[ActMode]
ACT_MODE_UNSPECIFIED: ActMode
ACT_MODE_PRIOR_ONLY: ActMode
ACT_MODE_RESIDUAL: ActMode
ACT_MODE_BEST_OF_N: ActMode

class GetServerInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ServerInfo(_message.Message):
    __slots__ = ("version", "max_message_bytes", "presets", "device", "max_batch_rows", "max_wait_us")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    PRESETS_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_ROWS_FIELD_NUMBER: _ClassVar[int]
    MAX_WAIT_US_FIELD_NUMBER: _ClassVar[int]
    version: str
    max_message_bytes: int
    presets: _containers.RepeatedScalarFieldContainer[str]
    device: str
    max_batch_rows: int
    max_wait_us: int
    def __init__(self, version: _Optional[str] = ..., max_message_bytes: _Optional[int] = ..., presets: _Optional[_Iterable[str]] = ..., device: _Optional[str] = ..., max_batch_rows: _Optional[int] = ..., max_wait_us: _Optional[int] = ...) -> None: ...

class AgentRef(_message.Message):
    __slots__ = ("agent_id",)
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    def __init__(self, agent_id: _Optional[str] = ...) -> None: ...

class CreateAgentRequest(_message.Message):
    __slots__ = ("agent_id", "preset", "overrides", "checkpoint", "background_training")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    PRESET_FIELD_NUMBER: _ClassVar[int]
    OVERRIDES_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    BACKGROUND_TRAINING_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    preset: str
    overrides: _containers.RepeatedScalarFieldContainer[str]
    checkpoint: str
    background_training: bool
    def __init__(self, agent_id: _Optional[str] = ..., preset: _Optional[str] = ..., overrides: _Optional[_Iterable[str]] = ..., checkpoint: _Optional[str] = ..., background_training: _Optional[bool] = ...) -> None: ...

class Counters(_message.Message):
    __slots__ = ("grad_steps", "actor_updates", "env_steps", "episodes", "policy_version", "vector_steps", "terminated_episodes")
    GRAD_STEPS_FIELD_NUMBER: _ClassVar[int]
    ACTOR_UPDATES_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    VECTOR_STEPS_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_EPISODES_FIELD_NUMBER: _ClassVar[int]
    grad_steps: int
    actor_updates: int
    env_steps: int
    episodes: int
    policy_version: int
    vector_steps: float
    terminated_episodes: int
    def __init__(self, grad_steps: _Optional[int] = ..., actor_updates: _Optional[int] = ..., env_steps: _Optional[int] = ..., episodes: _Optional[int] = ..., policy_version: _Optional[int] = ..., vector_steps: _Optional[float] = ..., terminated_episodes: _Optional[int] = ...) -> None: ...

class AgentInfo(_message.Message):
    __slots__ = ("agent_id", "config_toml", "obs_spec", "chunk_spec", "prior_kind", "counters", "policy_version", "ready", "max_k", "default_k", "background_training", "pending_demos", "critic_heads", "prior_checkpoints", "image_specs")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    CONFIG_TOML_FIELD_NUMBER: _ClassVar[int]
    OBS_SPEC_FIELD_NUMBER: _ClassVar[int]
    CHUNK_SPEC_FIELD_NUMBER: _ClassVar[int]
    PRIOR_KIND_FIELD_NUMBER: _ClassVar[int]
    COUNTERS_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    READY_FIELD_NUMBER: _ClassVar[int]
    MAX_K_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_K_FIELD_NUMBER: _ClassVar[int]
    BACKGROUND_TRAINING_FIELD_NUMBER: _ClassVar[int]
    PENDING_DEMOS_FIELD_NUMBER: _ClassVar[int]
    CRITIC_HEADS_FIELD_NUMBER: _ClassVar[int]
    PRIOR_CHECKPOINTS_FIELD_NUMBER: _ClassVar[int]
    IMAGE_SPECS_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    config_toml: str
    obs_spec: _tensor_pb2.TensorSpec
    chunk_spec: _tensor_pb2.TensorSpec
    prior_kind: str
    counters: Counters
    policy_version: int
    ready: bool
    max_k: int
    default_k: int
    background_training: bool
    pending_demos: int
    critic_heads: int
    prior_checkpoints: _containers.RepeatedScalarFieldContainer[int]
    image_specs: _containers.RepeatedCompositeFieldContainer[_tensor_pb2.TensorSpec]
    def __init__(self, agent_id: _Optional[str] = ..., config_toml: _Optional[str] = ..., obs_spec: _Optional[_Union[_tensor_pb2.TensorSpec, _Mapping]] = ..., chunk_spec: _Optional[_Union[_tensor_pb2.TensorSpec, _Mapping]] = ..., prior_kind: _Optional[str] = ..., counters: _Optional[_Union[Counters, _Mapping]] = ..., policy_version: _Optional[int] = ..., ready: _Optional[bool] = ..., max_k: _Optional[int] = ..., default_k: _Optional[int] = ..., background_training: _Optional[bool] = ..., pending_demos: _Optional[int] = ..., critic_heads: _Optional[int] = ..., prior_checkpoints: _Optional[_Iterable[int]] = ..., image_specs: _Optional[_Iterable[_Union[_tensor_pb2.TensorSpec, _Mapping]]] = ...) -> None: ...

class ListAgentsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListAgentsResponse(_message.Message):
    __slots__ = ("agents",)
    AGENTS_FIELD_NUMBER: _ClassVar[int]
    agents: _containers.RepeatedCompositeFieldContainer[AgentInfo]
    def __init__(self, agents: _Optional[_Iterable[_Union[AgentInfo, _Mapping]]] = ...) -> None: ...

class DeleteAgentResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Episode(_message.Message):
    __slots__ = ("obs", "actions", "rewards", "terminated", "proposal_noise", "proposal_chunks", "images")
    OBS_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_FIELD_NUMBER: _ClassVar[int]
    PROPOSAL_NOISE_FIELD_NUMBER: _ClassVar[int]
    PROPOSAL_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    obs: _tensor_pb2.Tensor
    actions: _tensor_pb2.Tensor
    rewards: _tensor_pb2.Tensor
    terminated: bool
    proposal_noise: _tensor_pb2.Tensor
    proposal_chunks: _tensor_pb2.Tensor
    images: _tensor_pb2.TensorMap
    def __init__(self, obs: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., actions: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., rewards: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., terminated: _Optional[bool] = ..., proposal_noise: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., proposal_chunks: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., images: _Optional[_Union[_tensor_pb2.TensorMap, _Mapping]] = ...) -> None: ...

class UploadDemosRequest(_message.Message):
    __slots__ = ("agent_id", "episode")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    episode: Episode
    def __init__(self, agent_id: _Optional[str] = ..., episode: _Optional[_Union[Episode, _Mapping]] = ...) -> None: ...

class UploadDemosResponse(_message.Message):
    __slots__ = ("episodes", "steps", "pending_demos", "demo_transitions")
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    PENDING_DEMOS_FIELD_NUMBER: _ClassVar[int]
    DEMO_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    episodes: int
    steps: int
    pending_demos: int
    demo_transitions: int
    def __init__(self, episodes: _Optional[int] = ..., steps: _Optional[int] = ..., pending_demos: _Optional[int] = ..., demo_transitions: _Optional[int] = ...) -> None: ...

class PretrainRequest(_message.Message):
    __slots__ = ("agent_id", "steps")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    steps: int
    def __init__(self, agent_id: _Optional[str] = ..., steps: _Optional[int] = ...) -> None: ...

class SelectPriorRequest(_message.Message):
    __slots__ = ("agent_id", "step")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    step: int
    def __init__(self, agent_id: _Optional[str] = ..., step: _Optional[int] = ...) -> None: ...

class PretrainProgress(_message.Message):
    __slots__ = ("step", "total", "train_loss", "val_loss", "done", "chosen_step", "demo_transitions", "checkpoint_steps")
    STEP_FIELD_NUMBER: _ClassVar[int]
    TOTAL_FIELD_NUMBER: _ClassVar[int]
    TRAIN_LOSS_FIELD_NUMBER: _ClassVar[int]
    VAL_LOSS_FIELD_NUMBER: _ClassVar[int]
    DONE_FIELD_NUMBER: _ClassVar[int]
    CHOSEN_STEP_FIELD_NUMBER: _ClassVar[int]
    DEMO_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_STEPS_FIELD_NUMBER: _ClassVar[int]
    step: int
    total: int
    train_loss: float
    val_loss: float
    done: bool
    chosen_step: int
    demo_transitions: int
    checkpoint_steps: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, step: _Optional[int] = ..., total: _Optional[int] = ..., train_loss: _Optional[float] = ..., val_loss: _Optional[float] = ..., done: _Optional[bool] = ..., chosen_step: _Optional[int] = ..., demo_transitions: _Optional[int] = ..., checkpoint_steps: _Optional[_Iterable[int]] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("agent_id", "request_id", "obs", "mode", "k", "seed", "return_candidates", "base_chunks", "noise", "images")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    RETURN_CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    BASE_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    NOISE_FIELD_NUMBER: _ClassVar[int]
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    request_id: str
    obs: _tensor_pb2.Tensor
    mode: ActMode
    k: int
    seed: int
    return_candidates: bool
    base_chunks: _tensor_pb2.Tensor
    noise: _tensor_pb2.Tensor
    images: _tensor_pb2.TensorMap
    def __init__(self, agent_id: _Optional[str] = ..., request_id: _Optional[str] = ..., obs: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., mode: _Optional[_Union[ActMode, str]] = ..., k: _Optional[int] = ..., seed: _Optional[int] = ..., return_candidates: _Optional[bool] = ..., base_chunks: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., noise: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., images: _Optional[_Union[_tensor_pb2.TensorMap, _Mapping]] = ...) -> None: ...

class ActTimings(_message.Message):
    __slots__ = ("queue_us", "compute_us", "total_us", "batch_rows", "batch_requests")
    QUEUE_US_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_US_FIELD_NUMBER: _ClassVar[int]
    TOTAL_US_FIELD_NUMBER: _ClassVar[int]
    BATCH_ROWS_FIELD_NUMBER: _ClassVar[int]
    BATCH_REQUESTS_FIELD_NUMBER: _ClassVar[int]
    queue_us: int
    compute_us: int
    total_us: int
    batch_rows: int
    batch_requests: int
    def __init__(self, queue_us: _Optional[int] = ..., compute_us: _Optional[int] = ..., total_us: _Optional[int] = ..., batch_rows: _Optional[int] = ..., batch_requests: _Optional[int] = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("request_id", "chunks", "q", "chosen", "candidates", "q_heads", "policy_version", "timings")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    CHUNKS_FIELD_NUMBER: _ClassVar[int]
    Q_FIELD_NUMBER: _ClassVar[int]
    CHOSEN_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    Q_HEADS_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    chunks: _tensor_pb2.Tensor
    q: _tensor_pb2.Tensor
    chosen: _tensor_pb2.Tensor
    candidates: _tensor_pb2.Tensor
    q_heads: _tensor_pb2.Tensor
    policy_version: int
    timings: ActTimings
    def __init__(self, request_id: _Optional[str] = ..., chunks: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., q: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., chosen: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., candidates: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., q_heads: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., policy_version: _Optional[int] = ..., timings: _Optional[_Union[ActTimings, _Mapping]] = ...) -> None: ...

class ActError(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ...) -> None: ...

class ActStreamResponse(_message.Message):
    __slots__ = ("request_id", "response", "error")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    RESPONSE_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    response: ActResponse
    error: ActError
    def __init__(self, request_id: _Optional[str] = ..., response: _Optional[_Union[ActResponse, _Mapping]] = ..., error: _Optional[_Union[ActError, _Mapping]] = ...) -> None: ...

class PushTransitionsRequest(_message.Message):
    __slots__ = ("agent_id", "session", "seq_no", "env_ids", "obs", "actions", "rewards", "terminated", "truncated", "next_obs", "proposal_noise", "proposal_chunks", "final_proposal_noise", "final_proposal_chunks", "images", "final_images")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    SEQ_NO_FIELD_NUMBER: _ClassVar[int]
    ENV_IDS_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    NEXT_OBS_FIELD_NUMBER: _ClassVar[int]
    PROPOSAL_NOISE_FIELD_NUMBER: _ClassVar[int]
    PROPOSAL_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    FINAL_PROPOSAL_NOISE_FIELD_NUMBER: _ClassVar[int]
    FINAL_PROPOSAL_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    FINAL_IMAGES_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    session: str
    seq_no: int
    env_ids: _tensor_pb2.Tensor
    obs: _tensor_pb2.Tensor
    actions: _tensor_pb2.Tensor
    rewards: _tensor_pb2.Tensor
    terminated: _tensor_pb2.Tensor
    truncated: _tensor_pb2.Tensor
    next_obs: _tensor_pb2.Tensor
    proposal_noise: _tensor_pb2.Tensor
    proposal_chunks: _tensor_pb2.Tensor
    final_proposal_noise: _tensor_pb2.Tensor
    final_proposal_chunks: _tensor_pb2.Tensor
    images: _tensor_pb2.TensorMap
    final_images: _tensor_pb2.TensorMap
    def __init__(self, agent_id: _Optional[str] = ..., session: _Optional[str] = ..., seq_no: _Optional[int] = ..., env_ids: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., obs: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., actions: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., rewards: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., terminated: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., truncated: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., next_obs: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., proposal_noise: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., proposal_chunks: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., final_proposal_noise: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., final_proposal_chunks: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., images: _Optional[_Union[_tensor_pb2.TensorMap, _Mapping]] = ..., final_images: _Optional[_Union[_tensor_pb2.TensorMap, _Mapping]] = ...) -> None: ...

class PushTransitionsResponse(_message.Message):
    __slots__ = ("accepted", "duplicate", "committed", "env_steps")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    COMMITTED_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    accepted: int
    duplicate: bool
    committed: int
    env_steps: int
    def __init__(self, accepted: _Optional[int] = ..., duplicate: _Optional[bool] = ..., committed: _Optional[int] = ..., env_steps: _Optional[int] = ...) -> None: ...

class TrainRequest(_message.Message):
    __slots__ = ("agent_id", "steps")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    steps: int
    def __init__(self, agent_id: _Optional[str] = ..., steps: _Optional[int] = ...) -> None: ...

class TrainResponse(_message.Message):
    __slots__ = ("steps", "grad_steps", "losses", "policy_version")
    class LossesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    STEPS_FIELD_NUMBER: _ClassVar[int]
    GRAD_STEPS_FIELD_NUMBER: _ClassVar[int]
    LOSSES_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    steps: int
    grad_steps: int
    losses: _containers.ScalarMap[str, float]
    policy_version: int
    def __init__(self, steps: _Optional[int] = ..., grad_steps: _Optional[int] = ..., losses: _Optional[_Mapping[str, float]] = ..., policy_version: _Optional[int] = ...) -> None: ...

class SetBackgroundTrainingRequest(_message.Message):
    __slots__ = ("agent_id", "enabled")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    ENABLED_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    enabled: bool
    def __init__(self, agent_id: _Optional[str] = ..., enabled: _Optional[bool] = ...) -> None: ...

class SaveCheckpointRequest(_message.Message):
    __slots__ = ("agent_id", "name")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    name: str
    def __init__(self, agent_id: _Optional[str] = ..., name: _Optional[str] = ...) -> None: ...

class LoadCheckpointRequest(_message.Message):
    __slots__ = ("agent_id", "name")
    AGENT_ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    agent_id: str
    name: str
    def __init__(self, agent_id: _Optional[str] = ..., name: _Optional[str] = ...) -> None: ...

class CheckpointInfo(_message.Message):
    __slots__ = ("name", "path", "bytes", "counters", "config_toml")
    NAME_FIELD_NUMBER: _ClassVar[int]
    PATH_FIELD_NUMBER: _ClassVar[int]
    BYTES_FIELD_NUMBER: _ClassVar[int]
    COUNTERS_FIELD_NUMBER: _ClassVar[int]
    CONFIG_TOML_FIELD_NUMBER: _ClassVar[int]
    name: str
    path: str
    bytes: int
    counters: Counters
    config_toml: str
    def __init__(self, name: _Optional[str] = ..., path: _Optional[str] = ..., bytes: _Optional[int] = ..., counters: _Optional[_Union[Counters, _Mapping]] = ..., config_toml: _Optional[str] = ...) -> None: ...

class ListCheckpointsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListCheckpointsResponse(_message.Message):
    __slots__ = ("checkpoints",)
    CHECKPOINTS_FIELD_NUMBER: _ClassVar[int]
    checkpoints: _containers.RepeatedCompositeFieldContainer[CheckpointInfo]
    def __init__(self, checkpoints: _Optional[_Iterable[_Union[CheckpointInfo, _Mapping]]] = ...) -> None: ...

class Latency(_message.Message):
    __slots__ = ("count", "p50_us", "p99_us", "mean_us")
    COUNT_FIELD_NUMBER: _ClassVar[int]
    P50_US_FIELD_NUMBER: _ClassVar[int]
    P99_US_FIELD_NUMBER: _ClassVar[int]
    MEAN_US_FIELD_NUMBER: _ClassVar[int]
    count: int
    p50_us: float
    p99_us: float
    mean_us: float
    def __init__(self, count: _Optional[int] = ..., p50_us: _Optional[float] = ..., p99_us: _Optional[float] = ..., mean_us: _Optional[float] = ...) -> None: ...

class AgentStats(_message.Message):
    __slots__ = ("counters", "demo_transitions", "online_transitions", "staged_steps", "pushed_steps", "duplicate_pushes", "losses", "q_mean", "q_min", "q_max", "act_requests", "act_batches", "mean_batch_rows", "max_batch_rows", "act_dropped", "act_latency", "queue_latency", "train_step_latency")
    class LossesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    COUNTERS_FIELD_NUMBER: _ClassVar[int]
    DEMO_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    ONLINE_TRANSITIONS_FIELD_NUMBER: _ClassVar[int]
    STAGED_STEPS_FIELD_NUMBER: _ClassVar[int]
    PUSHED_STEPS_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_PUSHES_FIELD_NUMBER: _ClassVar[int]
    LOSSES_FIELD_NUMBER: _ClassVar[int]
    Q_MEAN_FIELD_NUMBER: _ClassVar[int]
    Q_MIN_FIELD_NUMBER: _ClassVar[int]
    Q_MAX_FIELD_NUMBER: _ClassVar[int]
    ACT_REQUESTS_FIELD_NUMBER: _ClassVar[int]
    ACT_BATCHES_FIELD_NUMBER: _ClassVar[int]
    MEAN_BATCH_ROWS_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_ROWS_FIELD_NUMBER: _ClassVar[int]
    ACT_DROPPED_FIELD_NUMBER: _ClassVar[int]
    ACT_LATENCY_FIELD_NUMBER: _ClassVar[int]
    QUEUE_LATENCY_FIELD_NUMBER: _ClassVar[int]
    TRAIN_STEP_LATENCY_FIELD_NUMBER: _ClassVar[int]
    counters: Counters
    demo_transitions: int
    online_transitions: int
    staged_steps: int
    pushed_steps: int
    duplicate_pushes: int
    losses: _containers.ScalarMap[str, float]
    q_mean: float
    q_min: float
    q_max: float
    act_requests: int
    act_batches: int
    mean_batch_rows: float
    max_batch_rows: int
    act_dropped: int
    act_latency: Latency
    queue_latency: Latency
    train_step_latency: Latency
    def __init__(self, counters: _Optional[_Union[Counters, _Mapping]] = ..., demo_transitions: _Optional[int] = ..., online_transitions: _Optional[int] = ..., staged_steps: _Optional[int] = ..., pushed_steps: _Optional[int] = ..., duplicate_pushes: _Optional[int] = ..., losses: _Optional[_Mapping[str, float]] = ..., q_mean: _Optional[float] = ..., q_min: _Optional[float] = ..., q_max: _Optional[float] = ..., act_requests: _Optional[int] = ..., act_batches: _Optional[int] = ..., mean_batch_rows: _Optional[float] = ..., max_batch_rows: _Optional[int] = ..., act_dropped: _Optional[int] = ..., act_latency: _Optional[_Union[Latency, _Mapping]] = ..., queue_latency: _Optional[_Union[Latency, _Mapping]] = ..., train_step_latency: _Optional[_Union[Latency, _Mapping]] = ...) -> None: ...
