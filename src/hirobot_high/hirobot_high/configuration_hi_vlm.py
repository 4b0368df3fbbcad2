"""Configuration of the high-level policy: a small prefix-LM VLM over camera images and the conversation."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

# the camera that shows the whole scene in each domain: the high level looks at it (table bussing's
# front camera, not its shoulder one, which looks past the arm and loses objects behind it)
OVERVIEW_CAMERA = {"table_bussing": "front", "sandwich": "base", "grocery": "base"}
# Where the object the demos take first lies in the overview image: bussing demos take the farthest
# from the arm first (hirobot_sim.tasks), and the front camera looks back across the table, so the
# farther, the lower (the grounding head's evidence row against the object's x: correlation 0.89 over
# 30 layouts). Read by the demo-order choice of a new pick (policy.HighLevelRunner)
DEMO_ORDER_ROWS = {"table_bussing": "bottom"}
# The domain's task in plain words, with nothing ruled out or added: what the user's own words are
# weighed against when the demo-order choice asks which objects those words push down (policy)
PLAIN_TASK = {"table_bussing": "clean up the table"}


@dataclass
class HiVLMConfig:
    """Every field of the high-level policy (one model for all three domains).

    Inputs
      image_size: the overview camera is resized to this (the objects must stay visible: 160 px).
      image_grid: the image becomes image_grid x image_grid tokens.
      augment_shift: training-time random image shift in pixels (DrQ): a few hundred layouts are easy
        to memorize pixel by pixel; the high level needs what is there, not exactly where.
      user_tokens: each user turn enters as up to this many contextual MiniLM token features
        (the words matter: "not the bowl"); robot utterances and commands enter as one pooled
        sentence-embedding token each.
      user_sentence_token: each user turn also enters as its pooled sentence embedding, one more
        token: MiniLM was trained so that paraphrases lie close there ("hang on" is nearest "hold on"),
        which its token features alone do not give a model that saw a few phrasings.
      recent_commands: the latest issued commands also enter word by word (which object is in the
        gripper, where it goes), older ones as one token.
      max_turns: the most recent turns kept (the first user prompt is always kept).
      text_dim: MiniLM's width (384).
      state_dim: the robot's joint state (hirobot_sim World.state: arm joints, gripper 0 open .. 1
        closed, then the mobile base's x, y, yaw), zero-padded to this many values, enters as one
        prefix token (0: none). The image cannot tell a pick under way from one done (is the object in
        the gripper?) nor the grocery base at the shelf from one on its way: the joints can.
      state_dropout: in training, the share of examples whose state token is hidden, so a missing
        joint state (none received yet, a NaN) leaves a working model.
    Output
      vocab: the WordPiece ids the decoder can emit (a sub-vocabulary of MiniLM's, taken from the
        training targets: commands and utterances), stored with the checkpoint.
      max_command_tokens, max_utterance_tokens: decoding limits.
      utterance_first: the answer is utterance then command (else command then utterance). The
        command is then decoded given what the robot just said ("Ok, I'll leave the napkin."), where
        decoded first the object the user named pulled the command to it; the low level gets it
        ~10 tokens (~25 ms) later.
      command_loss_weight: the command's tokens (its [SEP] included) weigh this much in the mean
        next-token loss, the utterance's 1. The errors that count are one token of the command (which
        object); averaged with ~10 utterance tokens copied from the user's words, it is a small share
        of the loss.
    Architecture
      d_model, n_heads, layers, ff_mult: the prefix-LM transformer (prefix bidirectional, suffix causal).
    Grounding
      scene_labels: the pick commands of every domain. A head on the image tokens says, for each,
        whether that object is still to be picked (log-sum-exp over tokens, binary cross-entropy). It
        is trained first on rendered scenes whose truth the simulator knows (vision_pretrain.py): the
        answer's cross-entropy alone leaves objects unseen (the VLM named ones not on the table), and
        at inference it can constrain the commands (``affordances``). Empty: no head.
      scene_loss_weight: its weight beside the next-token loss when trained with the VLM (--grounding).
      freeze_vision: the image encoder and the head keep their (pretrained) weights in VLM training.
      image_dropout: in training, the share of examples whose image tokens are hidden (the scene token
        stays): a few hundred demo layouts are easy to memorize pixel by pixel, and a model that did
        so ignores what the head sees on a new table.
    Training
      lr, warmup_steps, betas, weight_decay, grad_clip, ema_decay: the low level's recipe.
    """

    image_size: int = 160
    image_grid: int = 5
    augment_shift: int = 8
    user_tokens: int = 20
    user_sentence_token: bool = False
    recent_commands: int = 2
    max_turns: int = 14
    text_dim: int = 384
    state_dim: int = 0
    state_dropout: float = 0.0
    vocab: tuple = ()
    max_command_tokens: int = 16
    max_utterance_tokens: int = 32
    utterance_first: bool = False
    command_loss_weight: float = 1.0
    scene_labels: tuple = ()
    scene_loss_weight: float = 1.0
    freeze_vision: bool = False
    image_dropout: float = 0.0
    d_model: int = 256
    n_heads: int = 4
    layers: int = 3
    ff_mult: int = 2
    lr: float = 3e-4
    warmup_steps: int = 300
    betas: tuple = (0.9, 0.95)
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.vocab = tuple(int(v) for v in self.vocab)
        self.scene_labels = tuple(self.scene_labels)
        self.betas = tuple(self.betas)
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model {self.d_model} must be divisible by n_heads {self.n_heads}")
        if self.image_size % 8 or self.image_size // 8 < self.image_grid:
            raise ValueError(f"image_size {self.image_size} must be a multiple of 8 and >= 8 * image_grid")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "HiVLMConfig":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown config field(s) {sorted(unknown)}: checkpoint from a newer hirobot?")
        return cls(**d)
