"""TensorDict keys used across compass_rl, defined once.

Per-robot entries live under the ``"agents"`` group, shaped ``[B, N, ...]`` for a
batch of ``B`` fleets of ``N`` robots (TorchRL's multi-agent convention).
"""

AGENTS = "agents"

#: Local observation ``[v_i (2), mu_Ni (1), v_e (2)]`` computed from neighbours only.
OBSERVATION = (AGENTS, "observation")
#: Absolute position ``[B, N, 2]`` (m, x east / y north). Policies may use only differences.
POSITION = (AGENTS, "position")
#: Velocity ``[B, N, 2]`` (m/s).
VELOCITY = (AGENTS, "velocity")
#: Commanded heading ``[B, N, 1]`` in degrees, aeronautical convention (North 0, East 90).
TARGET_HEADING = (AGENTS, "target_heading")
#: Commanded speed ``[B, N, 1]`` (m/s); 0 means stop.
TARGET_SPEED = (AGENTS, "target_speed")
#: Index of each robot's prompt in the command corpus ``[B, N]`` (-1: none).
PROMPT_INDEX = (AGENTS, "prompt_index")
#: Executed action: acceleration ``[B, N, 2]`` (m/s^2).
ACTION = (AGENTS, "action")
#: The centralised expert's label for the visited state (DAgger relabelling).
EXPERT_ACTION = (AGENTS, "expert_action")
#: Diagnostic per-robot reward ``[B, N, 1]`` (training is behaviour cloning).
REWARD = (AGENTS, "reward")
#: Simulation time ``[B, 1]`` (s) of the state.
TIME = "time"
#: Index of each robot's program (prompt + trace) in the reasoner's prefix cache ``[B, N]``.
PROGRAM_INDEX = (AGENTS, "program_index")
#: Feedback token ``f_i`` in the LM's embedding space ``[B, N, d_LM]`` (zeros before the first π).
FEEDBACK = (AGENTS, "feedback")
#: Reasoning state ``z_i``: the goal token's hidden state after ``ell`` layers ``[B, N, d_LM]``.
Z = (AGENTS, "z")
#: What the backbone reads ``[B, N, c]``: z, or the command (the oracle, the reader variant).
CONTEXT = (AGENTS, "context")
#: The backbone's output token ``π_i`` ``[B, N, d_backbone]`` (read by action head and ψ).
PI = (AGENTS, "pi")
#: How sure each robot's reading of its command is ``[B, N, 1]`` in [0, 1]
#: (:mod:`compass_rl.modules.gate`).
CONFIDENCE = (AGENTS, "confidence")
#: Whether each robot holds position because its command was not understood ``[B, N, 1]``.
HELD = (AGENTS, "held")
#: Root group of a policy's recurrent state (z, f, π), carried between control steps.
RECURRENT = "recurrent"
