"""Configuration of the low-level policy: a pi0-style flow-matching vision-language-action model."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class FlowVLAConfig:
    """Every field of the low-level policy. One config (and checkpoint) per domain.

    Input / output structure
      cameras: camera names, in the order their image tokens enter the prefix.
      image_size: images are resized from the robot's 224x224 to this before encoding.
      state_dim: joint-state length of the domain (7, 14, 17); padded to ``max_state_dim``.
      action_dim: action length of the domain (7, 14, 16); padded to ``max_action_dim`` with a mask,
        as pi0 does, so one architecture serves every embodiment.
      horizon: H, actions per chunk (50 at 50 Hz = 1 s).
      relative_action_dims: action dims predicted as an offset from the same entry of the current state
        (arm joints: the chunk's targets stay near where the arm is, so errors are small in radians);
        the others (grippers, base velocities) are absolute.
      heading_state_dims: state entries that are angles about the vertical (the mobile base's yaw, an
        unwrapped hinge angle): the state token gets their (cos, sin), which stay continuous where the
        angle wraps, in place of the normalized value. Opt-in (grocery: [16]): the grocery policy
        overshoots -pi turning to the table, past every demo's raw angle, but 2500 steps with it
        reached the table in 1 of 20 held-out episodes, the shipped policy in 3 (README).
    Architecture
      d_model, n_heads, ff_mult: transformer width, heads, MLP expansion.
      prefix_layers: layers of the bidirectional prefix transformer (images, command, state).
      expert_layers: layers of the action expert; each attends to the prefix (KV computed once per
        chunk) and to the other action tokens.
      image_grid: each camera becomes image_grid x image_grid pooled feature tokens ...
      keypoints: ... plus this many spatial-softmax keypoint tokens (expected x, y of a feature map:
        precise positions that average pooling loses). The conv features are FiLM-modulated by the
        command, so keypoints can follow the object it names.
      augment_shift: training-time random image shift in pixels (0: none; shifts blur where things are
        for fixed cameras, so it is off by default).
      target_loss_weight: weight of an auxiliary loss during training: the command tokens, after the
        prefix transformer, regress where the commanded object (or destination) is, in the robot's
        frame, known from the simulator. It teaches the prefix to find the object the words name;
        at inference only through goal_conditioning.
      goal_conditioning: the predicted target point (the target head's output) also conditions every
        action token of the expert, added to its flow-time embedding, so the expert is told where the
        command points instead of having to find it by attention (which, measured, it did not: at
        segment starts its samples went to different objects).
      goal_teacher_forcing, goal_noise_m: in training, this share of the samples whose target is known
        condition the expert on the true point, noised with this std (m) per axis, instead of the
        target head's estimate. Fed only the head's detached estimate, which is off early in training
        and is learned from the same prefix features, the expert learned to find the object through
        attention and to ignore the goal: fed the true point at inference, grocery's grasps held 3 of
        32, as with the head's. The noise keeps it reading the images too, as the head's estimate
        at inference is a few cm off. 0: the head's estimate always (checkpoints before it). Measured
        in grocery (0.8, 3 cm): no task-progress gain over the same steps without it (README).
      keypoint_camera: a camera fixed in the robot frame (see ``hirobot_sim.scene.FIXED_CAMERAS``) whose
        first keypoint map is trained, with a cross-entropy against a Gaussian at the pixel where the
        commanded object (or destination) is, to find that object ("" for none). This is the direct
        signal that teaches the FiLM-conditioned encoder which object the words name; keypoint_loss_weight
        weighs it. Training only, like the target loss.
      wrist_keypoint_cameras: cameras on an arm whose first keypoint map gets the same loss, the object's
        pixel found from where the camera was (forward kinematics of the joint state at that frame).
        The fixed camera sees the table from across it, a few pixels per object; the wrist camera sees
        the object grow under the gripper, the signal a descent needs (measured: picks that failed got
        within 2 cm in x-y above the object, then drifted 3-6 cm off on the way down).
      segment_start_boost, segment_start_steps: training samples from the first ``segment_start_steps``
        control steps of every skill segment are drawn ``1 + segment_start_boost`` times as often. There
        the arm stands still and only the words and the image say where to go; everywhere else,
        continuing the current motion explains most of the chunk, and a policy that learns that
        shortcut never leaves home (BC's copycat problem; measured: 15-37 cm off at segment starts,
        3 cm mid-segment, without the boost).
      text_dim, text_tokens: the command's sentence embedding (MiniLM: 384) becomes this many tokens.
    Inference
      num_steps: Euler integration steps of the flow from noise to actions (pi0: 10).
    Training
      lr, warmup_steps, betas, weight_decay, grad_clip, ema_decay: the paper's recipe (AdamW 0.9/0.95,
        no weight decay, clip 1, EMA 0.999, warm-up then constant).
    """

    # Input / output structure
    cameras: tuple = ("shoulder", "wrist")
    image_size: int = 96
    state_dim: int = 7
    action_dim: int = 7
    max_state_dim: int = 17
    max_action_dim: int = 16
    horizon: int = 50
    relative_action_dims: tuple = ()
    heading_state_dims: tuple = ()
    # Architecture
    d_model: int = 128
    n_heads: int = 4
    ff_mult: int = 4
    prefix_layers: int = 3
    expert_layers: int = 3
    image_grid: int = 4
    keypoints: int = 16
    augment_shift: int = 0
    target_loss_weight: float = 1.0
    goal_conditioning: bool = True
    goal_teacher_forcing: float = 0.0
    goal_noise_m: float = 0.03
    keypoint_camera: str = ""
    keypoint_loss_weight: float = 1.0
    wrist_keypoint_cameras: tuple = ()
    segment_start_boost: int = 3
    segment_start_steps: int = 25
    text_dim: int = 384
    text_tokens: int = 2
    dropout: float = 0.0
    # Inference
    num_steps: int = 10
    # Training
    lr: float = 3e-4
    warmup_steps: int = 500
    betas: tuple = (0.9, 0.95)
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.cameras = tuple(self.cameras)
        self.betas = tuple(self.betas)
        self.relative_action_dims = tuple(int(i) for i in self.relative_action_dims)
        self.wrist_keypoint_cameras = tuple(self.wrist_keypoint_cameras)
        self.heading_state_dims = tuple(int(i) for i in self.heading_state_dims)
        if any(not 0 <= i < min(self.action_dim, self.state_dim) for i in self.relative_action_dims):
            raise ValueError(f"relative_action_dims {self.relative_action_dims} must index both action and state")
        if any(not 0 <= i < self.state_dim for i in self.heading_state_dims) or \
                set(self.heading_state_dims) & set(self.relative_action_dims):
            raise ValueError(f"heading_state_dims {self.heading_state_dims} must index the state, "
                             "outside relative_action_dims")
        if self.keypoint_camera and (self.keypoint_camera not in self.cameras or not self.keypoints):
            raise ValueError(f"keypoint_camera {self.keypoint_camera!r} must be one of cameras {self.cameras} and keypoints > 0")
        if any(c not in self.cameras or c == self.keypoint_camera for c in self.wrist_keypoint_cameras) or \
                (self.wrist_keypoint_cameras and not self.keypoints):
            raise ValueError(f"wrist_keypoint_cameras {self.wrist_keypoint_cameras} must be cameras {self.cameras} "
                             "other than keypoint_camera, with keypoints > 0")
        if not 0.0 <= self.goal_teacher_forcing <= 1.0 or self.goal_noise_m < 0:
            raise ValueError(f"goal_teacher_forcing {self.goal_teacher_forcing} must be in [0, 1] and goal_noise_m "
                             f"{self.goal_noise_m} >= 0")
        if not self.cameras:
            raise ValueError("cameras must name at least one camera")
        if not 0 < self.state_dim <= self.max_state_dim:
            raise ValueError(f"state_dim {self.state_dim} must be in 1..max_state_dim={self.max_state_dim}")
        if not 0 < self.action_dim <= self.max_action_dim:
            raise ValueError(f"action_dim {self.action_dim} must be in 1..max_action_dim={self.max_action_dim}")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model {self.d_model} must be divisible by n_heads {self.n_heads}")
        if self.image_size % 8 or self.image_size // 8 < self.image_grid:
            raise ValueError(f"image_size {self.image_size} must be a multiple of 8 and >= 8 * image_grid")
        if self.horizon < 1 or self.num_steps < 1:
            raise ValueError("horizon and num_steps must be >= 1")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "FlowVLAConfig":
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown config field(s) {sorted(unknown)}: checkpoint from a newer hirobot?")
        return cls(**d)
