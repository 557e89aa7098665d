"""Start the paper's wiring from the reader variant: the reader folded into ``MLP([z ‖ x])``.

The reader variant (``context=command``) flies ``E([R(z) ‖ x])``: the command reader R (an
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

from compass_rl.modules.policy import ORACLE_DIM, CommandReader
from compass_rl.training import fit_schedule


def fold_widths(*, reader_hidden: int, student_hidden: int, obs_dim: int, hidden: int
                ) -> tuple[int, int, int]:
    """The ``encoder_hidden`` a backbone needs to hold the folded reader."""
    return (reader_hidden + 2 * obs_dim, student_hidden + 2 * obs_dim, hidden)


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


def distil_reader(reader: CommandReader, z: torch.Tensor, *, student_hidden: int, steps: int,
                  noise: float, mix: float = 0.0, lr: float = 1e-3, batch: int = 512,
                  seed: int = 0, schedule: str = "constant") -> tuple[nn.Sequential, list[float]]:
    """An MLP ``z -> command`` fitted to ``reader`` on states drawn from ``z`` ``[M, d]``
    (:func:`distil_batch`: a share ``mix`` of blends of two, then noise of a std up to
    ``noise``; z is standardised, so 1 is one standard deviation of the programs' spread),
    at ``lr`` throughout (``schedule="constant"``) or cosine-annealed to 0 over the steps
    (``"cosine"``).

    Returns:
        The student ``Linear-GELU-Linear-GELU-Linear`` and its loss per step.
    """
    if reader.anchors == 0 or len(reader.net) != 3:
        raise ValueError("distil_reader folds an anchor reader (train.reader_anchors > 0 with a "
                         "hidden layer); a linear reader folds directly")
    first = reader.net[0]
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        student = nn.Sequential(nn.Linear(first.in_features, first.out_features), nn.GELU(),
                                nn.Linear(first.out_features, student_hidden), nn.GELU(),
                                nn.Linear(student_hidden, ORACLE_DIM))
    student[0].load_state_dict(first.state_dict())
    opt = torch.optim.AdamW(student.parameters(), lr=lr, weight_decay=1e-4)
    anneal = fit_schedule(opt, schedule, steps, key="train.fold_schedule")
    gen = torch.Generator().manual_seed(seed)
    z = z.detach().float()
    losses = []
    for _ in range(steps):
        noisy = distil_batch(z, batch=batch, noise=noise, mix=mix, gen=gen)
        with torch.no_grad():
            target = reader(noisy)
        loss = (student(noisy) - target).square().sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if anneal is not None:
            anneal.step()
        losses.append(loss.item())
    return student, losses


@torch.no_grad()
def fold_into_encoder(encoder: nn.Sequential, *, student: nn.Sequential,
                      oracle_first: dict[str, torch.Tensor],
                      oracle_second: dict[str, torch.Tensor], obs_dim: int) -> None:
    """Write ``E([S(z) ‖ x])`` into ``encoder``, an MLP of widths
    ``[d + obs, r + 2 obs, s + 2 obs, h, h]`` (:func:`fold_widths`).

    Args:
        encoder: the backbone's input MLP (``Linear, GELU`` x 3 and a last ``Linear``).
        student: from :func:`distil_reader` (widths ``d -> r -> s -> 3``).
        oracle_first: ``weight`` ``[h, 3 + obs]`` and ``bias`` of E's first layer.
        oracle_second: ``weight`` ``[h, h]`` and ``bias`` of E's second layer.
        obs_dim: width of x.
    """
    linears = [m for m in encoder if isinstance(m, nn.Linear)]
    s1, s2, s3 = (m for m in student if isinstance(m, nn.Linear))
    r, s, o = s1.out_features, s2.out_features, obs_dim
    want = [s1.in_features + o, r + 2 * o, s + 2 * o, oracle_first["weight"].shape[0],
            oracle_second["weight"].shape[0]]
    have = [linears[0].in_features, *(m.out_features for m in linears)] if len(linears) == 4 else []
    if have != want:
        raise ValueError(f"the backbone's input MLP has widths {have or 'of another depth'}; "
                         f"the folded reader needs {want}: set policy.encoder_hidden="
                         f"{want[1:4]}")
    eye = torch.eye(o)
    l0, l1, l2, l3 = linears
    for layer in linears:
        layer.weight.zero_()
        layer.bias.zero_()
    d = s1.in_features
    l0.weight[:r, :d], l0.bias[:r] = s1.weight, s1.bias  # S's first layer on z
    l0.weight[r:r + o, d:], l0.weight[r + o:, d:] = eye, -eye  # [x, -x]
    l1.weight[:s, :r], l1.bias[:s] = s2.weight, s2.bias  # S's second layer
    # x = GELU(x) - GELU(-x), passed on as [x, -x] again
    l1.weight[s:s + o, r:r + o], l1.weight[s:s + o, r + o:] = eye, -eye
    l1.weight[s + o:, r:r + o], l1.weight[s + o:, r + o:] = -eye, eye
    w_c, w_x = oracle_first["weight"][:, :ORACLE_DIM], oracle_first["weight"][:, ORACLE_DIM:]
    l2.weight[:, :s] = w_c @ s3.weight  # E's first layer on [S(z) ‖ x]
    l2.weight[:, s:s + o], l2.weight[:, s + o:] = w_x, -w_x
    l2.bias.copy_(oracle_first["bias"] + w_c @ s3.bias)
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


def fold_reader_from(policy, path, prompts, *, student_hidden: int, steps: int, noise: float,
                     mix: float = 0.0, seed: int = 0, schedule: str = "constant") -> list[float]:
    """Fold the reader of the reader-variant checkpoint ``path`` into ``policy``'s input MLP
    (``policy`` reads z, its reasoner already holds the checkpoint's g and z statistics).

    The student is distilled on z of the training ``prompts``' programs at f = rest.

    Returns:
        The distillation loss per step.
    """
    from compass_rl.checkpoint import load_checkpoint
    from compass_rl.training import balance_classes

    source = load_checkpoint(path, expect=("policy", "fingerprint"))
    state, context = source["policy"], source.get("fingerprint", {}).get("context")
    if policy.context_mode != "latent" or context != "command" or "reader.net.2.weight" not in state:
        raise ValueError(f"train.fold_reader=true folds the anchor reader of a context=command "
                         f"checkpoint into a context=latent run; {path} holds context={context} "
                         f"and this run reads context={policy.context_mode}")
    width, anchors = state["reader.net.0.weight"].shape[0], state["reader.net.2.weight"].shape[0] - 1
    reader = CommandReader(embedding_dim=policy.reasoner.embedding_dim, hidden=width,
                           anchors=anchors)
    reader.load_state_dict({k[len("reader."):]: v for k, v in state.items()
                            if k.startswith("reader.")})
    reader.to(policy.reasoner.engine.device)
    z, _ = programs_z(policy, balance_classes(prompts))  # every class as often
    student, losses = distil_reader(reader.cpu(), z.cpu(), student_hidden=student_hidden,
                                    steps=steps, noise=noise, mix=mix, seed=seed,
                                    schedule=schedule)
    encoder = policy.backbone.encoder
    first = {k: state[f"backbone.encoder.0.{k}"] for k in ("weight", "bias")}
    second = {k: state[f"backbone.encoder.2.{k}"] for k in ("weight", "bias")}
    fold_into_encoder(encoder, student=student.to(first["weight"].device), oracle_first=first,
                      oracle_second=second, obs_dim=policy.backbone.obs_dim)
    return losses
