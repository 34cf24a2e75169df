"""Batch keys and store field names, named once for the whole package.

Model code reads batches only through these names; the store and the transforms
are the only places that know how episodes are laid out on disk.
"""

# ---- episode / store fields --------------------------------------------------------------
IMAGES = "images"  # dict camera -> (T, H, W, 3) uint8
PROPRIO = "proprio"  # (T, P) float32
ACTION = "action"  # (T, A) float32; rows where ACTION_MASK is False are ignored (zeros on disk)
ACTION_MASK = "action_mask"  # (T,) bool: step t has an action label ("has action")
INSTRUCTION = "instruction"  # str
TASK = "task"  # str
FPS = "fps"  # float
PHASE = "phase"  # (T,) int32 expert phase label per step (optional metadata, -1 if unknown)

# ---- batch keys (what a window sampler yields, what models read) ----------------------------
OBS_IMAGES = "observation.images"  # (B, K, V, 3, H, W) float in [0, 1] (views stacked in config order)
OBS_PROPRIO = "observation.proprio"  # (B, K, P) normalized
OBS_INSTRUCTION = "observation.instruction"  # list[str] of length B
OBS_INSTRUCTION_ID = "observation.instruction_id"  # (B,) long, index into the store's instruction vocabulary
ACTIONS = "action"  # (B, K, A) normalized
ACTIONS_MASK = "action_mask"  # (B, K) bool: labelled AND inside the episode
IN_EPISODE_MASK = "in_episode_mask"  # (B, K) bool: True where the step lies inside the episode (False = padding past its end)
TIMESTEP = "timestep"  # (B, K) long: step index inside the episode (clamped at the ends)
EPISODE_INDEX = "episode_index"  # (B,) long
EPISODE_LENGTH = "episode_length"  # (B,) long
FLOW = "flow"  # (B, K, V, 2, H, W) normalized flow (Eq. app_flow_norm), transition t -> t+1
LATENT_L = "latent.low"  # (B, K, D_l) Stage-I posterior means z^l
LATENT_H = "latent.high"  # (B, K, D_h) unfolded skill targets \bar z^h
BOUNDARY = "boundary"  # (B, K) float: unfolded boundary labels \bar b
LATENT_MASK = "latent_mask"  # (B, K) bool: transition index valid (t <= T-2, i.e. z^l_t exists)


def mask_key(key: str) -> str:
    """The key of ``key``'s row mask: a window sampler's source (WindowDataset(sources=...)) yields its rows under
    ``key`` and, beside them, (B, K) bool True where a row exists under ``mask_key(key)``."""
    return f"{key}_mask"


LATENT_L_MASK = mask_key(LATENT_L)  # (B, K) bool: z^l_t exists (t <= T-2)
LATENT_H_MASK = mask_key(LATENT_H)  # (B, K) bool: a skill target exists
BOUNDARY_MASK = mask_key(BOUNDARY)  # (B, K) bool: a boundary label exists
FLOW_MASK = mask_key(FLOW)  # (B, K) bool: the flow of transition t exists

# ---- what the models add to a batch or read from caches (himem.models, himem.artifacts.caches) ---------------------
OBS_TOKENS = "observation.tokens"  # (B, T, N, D) encoder tokens (ObservationEncoder(..., return_tokens=True)) for the planner
OBS_FEATURES = "observation.features"  # (B, T, D) cached encoder output x_t (frozen encoder; artifacts.caches.FeatureSource)
OBS_FEATURE_TOKENS = "observation.feature_tokens"  # (B, T, N, D) cached encoder tokens (policy.planner_obs_tokens)
OBS_CONV_STEM = "observation.conv_stem"  # (B, T, V, C, h, w) cached map after the frozen conv stages (finetune.freeze_conv_stages)
OBS_SPATIAL_READOUT = "observation.spatial_readout"  # (B, T, V, Q*5) cached pixel-query readout (frozen attention; artifacts.caches.ReadoutSource)
OBS_SPATIAL_MAP = "observation.spatial_map"  # (B, T, V, C, h, w) encoder feature map read by memory.spatial_read

# ---- the grounding warmup's frames (himem.data.grounding.GroundingFrames, himem.models.grounding) --------------------
GROUND_TARGET = "ground.target"  # (B, P) normalized end-effector position at the episode's first gripper event
GROUND_COLOUR = "ground.colour"  # (B,) long: palette entry of what is grasped there (policy.ground_colour_weight > 0)

# ---- skill discovery's motion-loss subsample (himem.data.discovery.DiscoveryDataset, himem.models.skills) ----------
MOTION_INDEX = "motion.index"  # (B, M) long: transition t whose *next* latent z^l_{t+1} is decoded
MOTION_IMAGES = "motion.images"  # (B, M, V, 3, H, W) float: o_{t+1}
MOTION_FLOW = "motion.flow"  # (B, M, V, 2, H, W) float: Phi_{t+1} (normalized by W, H)
MOTION_MASK = "motion.mask"  # (B, M) bool: the sample is real (episodes shorter than 3 transitions have none)
CROP_START = "crop.start"  # (B,) long: the step of the episode where its (cropped) latent rows start
