"""Start the paper's wiring from the reader variant: the reader folded into ``MLP([z ‖ x])``.

The reader variant (``model.context=command``) flies ``E([R(z) ‖ x])``: the command reader R (an
MLP and a softmax over rose anchors) and the oracle backbone's input MLP E. The paper's
wiring flies ``h⁰ = MLP([z ‖ x])``. A softmax is no MLP layer, so R is first distilled into
an MLP student S (two GELU layers; its first layer starts as R's), fitted to R's outputs on
blends of two training programs' z with noise added (an MLP fitted on the programs alone
generalises far worse than R, and one fitted around them alone misses R's sharp stop between
them). Then ``E([S(z) ‖ x])`` is written exactly as one MLP on
``[z ‖ x]``: x crosses S's layers as ``[x, −x]``, since ``GELU(x) − GELU(−x) = x``.

The result is a backbone of the paper's shape (z into its input MLP, every weight
trainable) that starts flying as the reader variant does; the later stages train it with
BC alone.
"""

from __future__ import annotations

import torch
from torch import nn

from compass_rl.checkpoint import load_checkpoint
from compass_rl.modules.reader import ORACLE_DIM, CommandReader
from compass_rl.training.aids import balance_classes

#: the student's second hidden width, its distillation steps (batches of 512), the largest
#: noise std added to the standardised z, and the share of each batch drawn as a blend of
#: two programs' z (docs/ablations.md: the fold's rows)
STUDENT_HIDDEN, FOLD_STEPS, FOLD_NOISE, FOLD_MIX = 512, 10000, 1.0, 1.0

#: the stop gate: GELU(a y) / a is ReLU(y) to within 0.17 / a at gain a;
#: the speed share below which it shrinks the heading part, its shrink at share 0, and the
#: share below which the speed part is 0
GATE_GAIN, GATE_SHARE, GATE_SHRINK, GATE_FLOOR = 50.0, 0.7, 0.2, 0.1
#: units of each of the gate's two layers
GATE_UNITS = 6


def fold_widths(*, reader_hidden: int, obs_dim: int, hidden: int,
                student_hidden: int = STUDENT_HIDDEN) -> tuple[int, ...]:
    """The ``encoder_hidden`` a backbone needs to hold the folded reader and its stop gate."""
    gate = GATE_UNITS + 2 * obs_dim
    return (reader_hidden + 2 * obs_dim, student_hidden + 2 * obs_dim, gate, gate, hidden)


def stop_gate(command: torch.Tensor) -> torch.Tensor:
    """The stop gate on commands ``[*, 3]`` (``[v / 5, s / 5]``), as two GELU layers compute it:
    the speed share s' = ReLU(s − GATE_FLOOR) / (1 − GATE_FLOOR), and each heading component
    shrunk toward 0 by ``GATE_SHRINK · ReLU(GATE_SHARE − s)`` (soft thresholding). A command
    at cruise speed passes unchanged; one read near stop (s < 0.1, |v| < 0.1) becomes stop."""
    a, g = GATE_GAIN, nn.functional.gelu
    v, share = command[..., :2], command[..., 2:]
    shrink = GATE_SHRINK * g(a * (GATE_SHARE - share)) / a
    gated = (g(a * (v - shrink)) - g(a * (-v - shrink))) / a
    return torch.cat([gated, g(a * (share - GATE_FLOOR)) / (a * (1 - GATE_FLOOR))], -1)


def distil_batch(z: torch.Tensor, *, batch: int, noise: float, mix: float,
                 gen: torch.Generator) -> torch.Tensor:
    """``batch`` states drawn from ``z`` ``[M, d]``: a share ``mix`` of them (each with that
    probability) a blend ``λ z_i + (1 − λ) z_j`` of two, λ uniform in [0, 1], then each with
    Gaussian noise of a std uniform in ``[0, noise]``."""
    base = z[torch.randint(len(z), (batch,), generator=gen)]
    if mix > 0:
        other = z[torch.randint(len(z), (batch,), generator=gen)]
        lam = torch.rand(batch, 1, generator=gen)
        lam[torch.rand(batch, generator=gen) >= mix] = 1.0
        base = lam * base + (1 - lam) * other
    scale = noise * torch.rand(batch, 1, generator=gen)
    return base + scale * torch.randn(batch, z.shape[-1], generator=gen)


def distil_reader(reader: CommandReader, z: torch.Tensor, *, steps: int = FOLD_STEPS,
                  student_hidden: int = STUDENT_HIDDEN, lr: float = 1e-3, batch: int = 512,
                  seed: int = 0) -> tuple[nn.Sequential, list[float]]:
    """An MLP ``z -> command`` fitted to ``reader``'s command (squared error) on states drawn
    from ``z`` ``[M, d]`` (:func:`distil_batch`: a share :data:`FOLD_MIX` of blends of two,
    then noise of a std up to :data:`FOLD_NOISE`; z is standardised, so 1 is one standard
    deviation of the programs' spread), at ``lr`` cosine-annealed to 0 over the steps.

    Returns:
        The student ``Linear-GELU-Linear-GELU-Linear`` (``d -> r -> s -> 3``) and its loss
        per step.
    """
    if reader.anchors == 0 or len(reader.net) != 3:
        raise ValueError("distil_reader folds an anchor reader (model.reader.anchors > 0 with a "
                         "hidden layer); a linear reader folds directly")
    first = reader.net[0]
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        student = nn.Sequential(nn.Linear(first.in_features, first.out_features), nn.GELU(),
                                nn.Linear(first.out_features, student_hidden), nn.GELU(),
                                nn.Linear(student_hidden, ORACLE_DIM))
    student[0].load_state_dict(first.state_dict())
    opt = torch.optim.AdamW(student.parameters(), lr=lr, weight_decay=1e-4)
    anneal = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, steps))
    gen = torch.Generator().manual_seed(seed)
    z = z.detach().float()
    losses = []
    for _ in range(steps):
        noisy = distil_batch(z, batch=batch, noise=FOLD_NOISE, mix=FOLD_MIX, gen=gen)
        with torch.no_grad():
            want = reader(noisy)
        loss = (student(noisy) - want).square().sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        anneal.step()
        losses.append(loss.item())
    return student, losses


def _passthrough(layer: nn.Linear, row: int, col: int, o: int) -> None:
    """Pass x, arriving after a GELU as ``[x, −x]`` at column ``col``, on as ``[x, −x]`` at
    row ``row`` (x = GELU(x) − GELU(−x))."""
    eye, pos, neg = torch.eye(o), slice(col, col + o), slice(col + o, col + 2 * o)
    layer.weight[row:row + o, pos], layer.weight[row:row + o, neg] = eye, -eye
    layer.weight[row + o:row + 2 * o, pos], layer.weight[row + o:row + 2 * o, neg] = -eye, eye


def _write_gate(g1: nn.Linear, g2: nn.Linear, s3: nn.Linear, s: int, o: int) -> None:
    """S's last layer and :func:`stop_gate`'s first layer into ``g1`` (on S's hidden units),
    the gate's second into ``g2``; x passes both."""
    a, k = GATE_GAIN, GATE_UNITS
    w, b = s3.weight, s3.bias
    g1.weight[0:2, :s], g1.bias[0:2] = a * w[:2], a * b[:2]  # a v
    g1.weight[2:4, :s], g1.bias[2:4] = -a * w[:2], -a * b[:2]  # -a v
    g1.weight[4, :s], g1.bias[4] = -a * w[2], a * (GATE_SHARE - b[2])  # a (share0 - s)
    g1.weight[5, :s], g1.bias[5] = a * w[2], a * (b[2] - GATE_FLOOR)  # a (s - floor)
    _passthrough(g1, k, s, o)
    for i in range(2):  # a (v - shrink) and a (-v - shrink), a v = G(a v) - G(-a v)
        g2.weight[i, i], g2.weight[i, 2 + i], g2.weight[i, 4] = 1.0, -1.0, -GATE_SHRINK
        g2.weight[2 + i, i], g2.weight[2 + i, 2 + i], g2.weight[2 + i, 4] = -1.0, 1.0, -GATE_SHRINK
    g2.weight[4, 5], g2.weight[5, 5] = 1.0, -1.0  # G(a (s - floor)) passed on as [y, -y]
    _passthrough(g2, k, k, o)


@torch.no_grad()
def fold_into_encoder(encoder: nn.Sequential, *, student: nn.Sequential,
                      oracle_first: dict[str, torch.Tensor],
                      oracle_second: dict[str, torch.Tensor], obs_dim: int) -> None:
    """Write ``E([stop_gate(S(z)) ‖ x])`` into ``encoder``, an MLP of widths
    ``[d + obs, r + 2 obs, s + 2 obs, 6 + 2 obs, 6 + 2 obs, h, h]`` (:func:`fold_widths`).

    Args:
        encoder: the backbone's input MLP (``Linear, GELU`` layers and a last ``Linear``).
        student: from :func:`distil_reader` (widths ``d -> r -> s -> 3``).
        oracle_first: ``weight`` ``[h, 3 + obs]`` and ``bias`` of E's first layer.
        oracle_second: ``weight`` ``[h, h]`` and ``bias`` of E's second layer.
        obs_dim: width of x.
    """
    linears = [m for m in encoder if isinstance(m, nn.Linear)]
    s1, s2, s3 = (m for m in student if isinstance(m, nn.Linear))
    r, s, o = s1.out_features, s2.out_features, obs_dim
    widths = fold_widths(reader_hidden=r, student_hidden=s, obs_dim=o,
                         hidden=oracle_first["weight"].shape[0])
    want = [s1.in_features + o, *widths, oracle_second["weight"].shape[0]]
    have = ([linears[0].in_features, *(m.out_features for m in linears)]
            if len(linears) == len(want) - 1 else [])
    if have != want:
        raise ValueError(f"the backbone's input MLP has widths {have or 'of another depth'}; "
                         f"the folded reader needs {want}: set backbone.encoder_hidden="
                         f"{want[1:-1]}")
    eye = torch.eye(o)
    for layer in linears:
        layer.weight.zero_()
        layer.bias.zero_()
    l0, l1, *rest = linears
    d = s1.in_features
    l0.weight[:r, :d], l0.bias[:r] = s1.weight, s1.bias  # S's first layer on z
    l0.weight[r:r + o, d:], l0.weight[r + o:, d:] = eye, -eye  # [x, -x]
    l1.weight[:s, :r], l1.bias[:s] = s2.weight, s2.bias  # S's second layer
    _passthrough(l1, s, r, o)
    w_c, w_x = oracle_first["weight"][:, :ORACLE_DIM], oracle_first["weight"][:, ORACLE_DIM:]
    g1, g2, l2, l3 = rest
    _write_gate(g1, g2, s3, s, o)
    a, k = GATE_GAIN, GATE_UNITS  # E's first layer on [v', s'], each (G(.) - G(-.)) / a
    l2.weight[:, 0:2], l2.weight[:, 2:4] = w_c[:, :2] / a, -w_c[:, :2] / a
    speed = w_c[:, 2] / (a * (1 - GATE_FLOOR))
    l2.weight[:, 4], l2.weight[:, 5] = speed, -speed
    l2.bias.copy_(oracle_first["bias"])
    col = k
    l2.weight[:, col:col + o], l2.weight[:, col + o:] = w_x, -w_x
    l3.weight.copy_(oracle_second["weight"])
    l3.bias.copy_(oracle_second["bias"])


@torch.no_grad()
def programs_z(policy, prompts) -> tuple[torch.Tensor, torch.Tensor]:
    """z at f = rest of every program of ``prompts``, in order, and the position in
    ``prompts`` of each program's prompt."""
    table, count = policy.programs.table, policy.programs.count
    owner = torch.tensor([i for i, p in enumerate(prompts) for _ in range(int(count[p.index]))])
    rows = torch.cat([table[p.index, :int(count[p.index])] for p in prompts])
    return torch.cat([policy.z_at_rest(r) for r in rows.split(64)]), owner


def folds_reader(stage: str, context: str, source_config: dict | None) -> bool:
    """Whether a run of ``stage`` reading ``context`` folds the reader of the checkpoint it
    starts from (run config ``source_config``; None: no checkpoint): a ``latent`` run past
    the oracle from a ``command`` one."""
    return (stage != "oracle" and context == "latent" and source_config is not None
            and source_config["stage"] != "oracle"
            and source_config["model"]["context"] == "command")


def fold_reader_from(policy, path, prompts, *, steps: int = FOLD_STEPS, seed: int = 0,
                     student_hidden: int = STUDENT_HIDDEN) -> list[float]:
    """Fold the reader of the reader-variant checkpoint ``path`` into ``policy``'s input MLP
    (``policy`` reads z, its reasoner already holds the checkpoint's g and z statistics).

    The student is distilled on z of the training ``prompts``' programs at f = rest.

    Returns:
        The distillation loss per step.
    """
    source = load_checkpoint(path, expect=("policy", "fingerprint"))
    state, context = source["policy"], source.get("fingerprint", {}).get("context")
    if policy.context_mode != "latent" or context != "command" or "reader.net.2.weight" not in state:
        raise ValueError(f"the fold takes the anchor reader of a model.context=command "
                         f"checkpoint into a model.context=latent run; {path} holds "
                         f"context={context} and this run reads context={policy.context_mode}")
    width, anchors = state["reader.net.0.weight"].shape[0], state["reader.net.2.weight"].shape[0] - 1
    reader = CommandReader(embedding_dim=policy.reasoner.embedding_dim, hidden=width,
                           anchors=anchors)
    reader.load_state_dict({k[len("reader."):]: v for k, v in state.items()
                            if k.startswith("reader.")})
    reader.to(policy.reasoner.engine.device)
    z, _ = programs_z(policy, balance_classes(prompts))  # every class as often
    student, losses = distil_reader(reader.cpu(), z.cpu(), steps=steps, seed=seed,
                                    student_hidden=student_hidden)
    encoder = policy.backbone.encoder
    first = {k: state[f"backbone.encoder.0.{k}"] for k in ("weight", "bias")}
    second = {k: state[f"backbone.encoder.2.{k}"] for k in ("weight", "bias")}
    fold_into_encoder(encoder, student=student.to(first["weight"].device), oracle_first=first,
                      oracle_second=second, obs_dim=policy.backbone.obs_dim)
    return losses
