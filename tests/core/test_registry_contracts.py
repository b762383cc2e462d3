"""Contract tests over every registered name of all six registries.

Each test is parametrised over what the registry lists when the tests are collected
(``Registry.names()``, the listing ``list_plugins`` reports), so a new built-in or an installed
plug-in is checked without editing this file. Each registry's contract is one ``check_*``
function; a negative control registers a deliberately broken object for one test (the
registry is restored afterwards) and shows that the check rejects it.

- projections: shape, exact zeros at invalid entries, finite, non-negative, the marginals the
  projection promises, a padded item equals the item alone, empty inputs, the caller's tensors
  untouched, the documented dtype, a finite gradient that is 0 at invalid entries.
- embeddings: built as the heads build them (``build_embedding``) and run on the condition of
  the head they belong to: token shapes and dtype, finite, item-wise, deterministic, inputs
  untouched, a gradient for every parameter and for the incoming tokens.
- losses: a finite scalar >= 0 in the documented dtype, minimal (about 0) at the target,
  blind to masked entries, bool target = float target, a gradient (0 at masked entries), a
  connected 0 without valid entries.
- scorers: one finite score per item (and per row with ``rows=True``), deterministic, the
  global random stream and the inputs untouched, the true matches scoring no lower than wrong
  ones, and the same through ``sample(..., num_samples=K)``. A scorer may return ``(scores,
  extras)``: extras is then a dict of per-item tensors.
- denoisers (the rest is in ``test_contracts.py``): config JSON round trip, a misspelled key
  refused with a suggestion, the registry names the config refers to exist.
- adapters (the rest is in ``test_contracts.py``): on the hosts each adapter documents (the
  upstream interface's stand-in and the reference host the product ships), ``check_host``
  passes, every tap exists, and wrap + unwrap leaves the host's state and hooks as before.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import re
from typing import Any, Callable, Mapping, Optional

import pytest
import torch
from torch import Tensor, nn

import diffreg_plugin as drp
from diffreg_plugin.embeddings import build_embedding
from diffreg_plugin.registry import BUILTIN, REGISTRIES

PROJECTION_NAMES = drp.PROJECTIONS.names()
EMBEDDING_NAMES = drp.EMBEDDINGS.names()
DENOISER_NAMES = drp.DENOISERS.names()
ADAPTER_NAMES = drp.ADAPTERS.names()
LOSS_NAMES = drp.LOSSES.names()
SCORER_NAMES = drp.SCORERS.names()

#: registry key (as in ``list_plugins``) -> the names this module's tests are parametrised over.
CONTRACTS = {
    "projections": PROJECTION_NAMES,
    "embeddings": EMBEDDING_NAMES,
    "denoisers": DENOISER_NAMES,
    "adapters": ADAPTER_NAMES,
    "losses": LOSS_NAMES,
    "scorers": SCORER_NAMES,
}

F64 = torch.float64


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_every_registry_has_a_contract_and_lists_what_list_plugins_reports():
    plugins = drp.list_plugins()
    assert set(plugins) == set(REGISTRIES) == set(CONTRACTS)
    for kind, registry in REGISTRIES.items():
        names = registry.names()
        assert names, f"registry {kind!r} is empty"
        assert CONTRACTS[kind] == names == sorted(plugins[kind])
        for name in names:
            assert isinstance(plugins[kind][name], str) and plugins[kind][name]
            assert registry.get(name) is not None


@pytest.fixture
def temporarily():
    """``register(registry, name, obj)`` for one test; the name is removed again afterwards.

    The registries have no public ``unregister``: the test's own name is popped from the
    registry's tables, and the fixture checks that the listing is back to what it was.
    """
    added = []

    def register(registry, name: str, obj: Any) -> Any:
        before = registry.names()  # the built-ins are imported first
        assert name not in before
        registry.register(name, obj, provider="contract-tests")
        added.append((registry, name, before))
        assert name in registry.names()
        return registry.get(name)

    yield register
    for registry, name, before in reversed(added):
        registry._objects.pop(name, None)
        registry._providers.pop(name, None)
        assert registry.names() == before


def controls(*pairs: tuple) -> list:
    """``(broken object, the message its check must fail with)`` pairs as named params."""
    return [pytest.param(obj, caught, id=obj.__name__.strip("_")) for obj, caught in pairs]


def assert_untouched(before: dict, after: dict) -> None:
    for key, value in before.items():
        assert torch.equal(after[key], value), f"the caller's {key} was modified"


# ----- projections ------------------------------------------------------------------------------
#: What each projection promises about the sums of its valid rows and columns (the module
#: docstring of ``diffreg_plugin.projections``); names not listed get the generic checks only.
#: "rows": each valid row of an item with a valid column sums to 1; "balanced" (Sinkhorn
#: without dustbin): rows sum to min(m, n) / m and columns to min(m, n) / n (at convergence);
#: "at_most_one": no valid row or column sums above 1.
MARGINALS = {
    "softmax": "rows",
    "dual_softmax": "at_most_one",
    "sinkhorn": "balanced",
    "contract_half_softmax": "rows",  # the negative control below
}
#: option name -> values tried besides the default, for every projection that takes it.
OPTION_VARIANTS = {"dustbin": (1.0,), "impl": ("exp",), "temperature": (0.5,)}


def projection_options(fn: Callable) -> list[dict]:
    params = inspect.signature(fn).parameters
    cases: list[dict] = [{}]
    for option, values in OPTION_VARIANTS.items():
        if option in params:
            cases += [{option: value} for value in values]
    return cases


def projection_inputs(dtype=F64) -> tuple[Tensor, Tensor, Tensor]:
    """(3, 5, 4) logits; item 0 all valid, item 1 with a row and a column padded (not at the
    end), item 2 without a valid row."""
    logits = 2.0 * torch.randn(3, 5, 4, generator=gen(0), dtype=F64)
    mask0 = torch.ones(3, 5, dtype=torch.bool)
    mask1 = torch.ones(3, 4, dtype=torch.bool)
    mask0[1, 1] = False
    mask1[1, 2] = False
    mask0[2] = False
    return logits.to(dtype), mask0, mask1


def check_marginals(name: str, fn: Callable, options: dict) -> None:
    promise = MARGINALS.get(name)
    if promise == "balanced" and options.get("dustbin") is not None:
        promise = "at_most_one"  # the dustbin keeps the rest of each row's and column's mass
    if promise is None:
        return
    logits, mask0, mask1 = projection_inputs()
    if "iters" in inspect.signature(fn).parameters:
        options = {**options, "iters": 500}  # columns converge (rows hold after any number)
    out = fn(logits, mask0, mask1, **options)
    for b in range(out.shape[0]):
        item = out[b][mask0[b]][:, mask1[b]]
        m, n = item.shape
        if m == 0 or n == 0:
            continue
        rows, cols = item.sum(1), item.sum(0)
        msg = f"item {b}: marginals break the promise {promise!r}"
        if promise == "rows":
            torch.testing.assert_close(rows, torch.ones_like(rows), msg=msg)
        elif promise == "balanced":
            k = min(m, n)
            torch.testing.assert_close(rows, torch.full_like(rows, k / m), msg=msg)
            expected = torch.full_like(cols, k / n)
            torch.testing.assert_close(cols, expected, atol=1e-6, rtol=0, msg=msg)
        else:
            assert bool((rows <= 1 + 1e-9).all()) and bool((cols <= 1 + 1e-9).all()), msg


def check_projection(name: str, fn: Callable, options: dict) -> None:
    logits, mask0, mask1 = projection_inputs()
    before = {"logits": logits.clone(), "mask0": mask0.clone(), "mask1": mask1.clone()}
    out = fn(logits, mask0, mask1, **options)
    assert_untouched(before, {"logits": logits, "mask0": mask0, "mask1": mask1})
    assert isinstance(out, Tensor) and out.shape == logits.shape
    assert out.dtype == F64, f"float64 in, {out.dtype} out"
    assert bool(torch.isfinite(out).all())
    valid = mask0[:, :, None] & mask1[:, None, :]
    assert bool((out[~valid] == 0).all()), "not exactly 0 at invalid entries"
    assert bool((out >= 0).all())
    for b in range(out.shape[0]):  # a padded item equals the item alone
        cropped = logits[b : b + 1][:, mask0[b]][:, :, mask1[b]]
        alone = fn(cropped, None, None, **options)
        torch.testing.assert_close(
            out[b][mask0[b]][:, mask1[b]], alone[0], msg=f"padded item {b} != the item alone"
        )
    check_marginals(name, fn, options)
    for dtype in (torch.float32, torch.bfloat16):  # the compute dtype: >= float32
        low = fn(logits.to(dtype), mask0, mask1, **options)
        assert low.dtype == torch.promote_types(dtype, torch.float32)
        assert bool(torch.isfinite(low).all())
    for shape in ((2, 0, 4), (2, 4, 0), (0, 4, 4)):
        empty = fn(torch.zeros(shape, dtype=F64), None, None, **options)
        assert empty.shape == shape and empty.dtype == F64
    grad_in = logits.clone().requires_grad_(True)
    weights = torch.randn(logits.shape, generator=gen(1), dtype=F64)
    (fn(grad_in, mask0, mask1, **options) * weights).sum().backward()
    assert grad_in.grad is not None and bool(torch.isfinite(grad_in.grad).all())
    assert bool((grad_in.grad[~valid] == 0).all()), "a gradient at invalid entries"


@pytest.mark.parametrize(
    ("name", "options"),
    [
        pytest.param(name, options, id=f"{name}-{options or 'defaults'}")
        for name in PROJECTION_NAMES
        for options in projection_options(drp.PROJECTIONS.get(name))
    ],
)
def test_every_projection_keeps_its_contract(name, options):
    check_projection(name, drp.PROJECTIONS.get(name), options)


def _ignores_masks(logits, mask0=None, mask1=None, temperature=1.0):
    return torch.softmax(logits.to(torch.promote_types(logits.dtype, torch.float32)), -1)


def _edits_the_input(logits, mask0=None, mask1=None):
    return drp.softmax(logits.sub_(logits.amax(-1, keepdim=True)), mask0, mask1)


def _couples_the_batch(logits, mask0=None, mask1=None):
    return drp.softmax(logits / logits.detach().std().clamp_min(1e-3), mask0, mask1)


def _casts_to_float32(logits, mask0=None, mask1=None):
    return drp.softmax(logits.float(), mask0, mask1)


def _half_softmax(logits, mask0=None, mask1=None):
    return 0.5 * drp.softmax(logits, mask0, mask1)


@pytest.mark.parametrize(
    ("broken", "caught"),
    controls(
        (_ignores_masks, "not exactly 0 at invalid entries"),
        (_edits_the_input, "the caller's logits was modified"),
        (_couples_the_batch, "padded item 0 != the item alone"),
        (_casts_to_float32, "float64 in, torch.float32 out"),
        (_half_softmax, "marginals break the promise 'rows'"),
    ),
)
def test_negative_control_broken_projections_fail_the_contract(broken, caught, temporarily):
    name = "contract_half_softmax" if broken is _half_softmax else "contract_broken"
    fn = temporarily(drp.PROJECTIONS, name, broken)
    with pytest.raises(AssertionError, match=re.escape(caught)):
        check_projection(name, fn, {})


# ----- embeddings -------------------------------------------------------------------------------
def embedding_home(name: str) -> str:
    """The head an embedding belongs to: the head that uses it by default, else a head of the
    embedding's own module, else ``generic``."""
    cls = drp.EMBEDDINGS.get(name)
    heads = [(head, drp.DENOISERS.get(head)) for head in DENOISER_NAMES]
    for head, denoiser in heads:
        if getattr(denoiser.config_class(), "embedding", None) == name:
            return head
    for head, denoiser in heads:
        if denoiser.__module__ == getattr(cls, "__module__", None):
            return head
    return "generic"


def run_embedding(name: str, seed: int = 0) -> dict:
    """Build ``name`` as its head does and run it on that head's example condition."""
    head = drp.create_denoiser(embedding_home(name), embedding=name).eval()
    cfg = head.config
    defaults = head.embedding_defaults() if hasattr(head, "embedding_defaults") else {}
    torch.manual_seed(seed)
    emb = build_embedding(name, cfg.d_model, cfg.embedding_options, defaults).eval()
    assert isinstance(emb, nn.Module)
    cond = head.example_condition(generator=gen(1))
    B, M, N = cond.shape
    d = cfg.d_model
    logits = torch.randn(B, M, N, generator=gen(2), dtype=cond.dtype)
    p_t = drp.softmax(logits, cond.mask0, cond.mask1).to(cond.dtype)
    tok0 = torch.randn(B, M, d, generator=gen(3), dtype=cond.dtype).requires_grad_(True)
    tok1 = torch.randn(B, N, d, generator=gen(4), dtype=cond.dtype).requires_grad_(True)
    tokens = drp.Tokens(tok0, tok1)
    watched = {"p_t": p_t, "tok0": tok0, "tok1": tok1}
    watched.update({f: getattr(cond, f) for f in ("feats0", "feats1", "pos0", "pos1")})
    watched = {k: v for k, v in watched.items() if isinstance(v, Tensor)}
    before = {k: v.detach().clone() for k, v in watched.items()}
    out = emb(p_t, cond, tokens)
    assert_untouched(before, {k: v.detach() for k, v in watched.items()})
    return dict(emb=emb, cond=cond, p_t=p_t, tokens=tokens, out=out, B=B, M=M, N=N, d=d)


def token_tensors(out: Any) -> list[Tensor]:
    return [x for x in out if isinstance(x, Tensor)]


def check_embedding(name: str) -> None:
    run = run_embedding(name)
    emb, cond, p_t, tokens, out = run["emb"], run["cond"], run["p_t"], run["tokens"], run["out"]
    B, M, N, d = run["B"], run["M"], run["N"], run["d"]
    assert isinstance(out, tuple) and len(out) == 4, "an embedding returns Tokens"
    tok0, tok1, pe0, pe1 = out
    assert tok0.shape == (B, M, d) and tok1.shape == (B, N, d)
    assert tok0.dtype == tokens.tok0.dtype and tok1.dtype == tokens.tok1.dtype
    for pe, length in ((pe0, M), (pe1, N)):
        assert pe is None or (isinstance(pe, Tensor) and pe.shape[:2] == (B, length))
    assert all(bool(torch.isfinite(x).all()) for x in token_tensors(out))
    with torch.no_grad():  # deterministic, and item-wise: item 0 ignores item 1's matrix
        again = emb(p_t, cond, tokens)
        noise = torch.rand(p_t.shape, generator=gen(5), dtype=p_t.dtype)
        other = torch.where(torch.arange(B)[:, None, None] > 0, noise, p_t)
        other = other.masked_fill(~cond.pair_mask, 0.0)
        moved = emb(other, cond, tokens)
    for x, y, z in zip(token_tensors(out), token_tensors(again), token_tensors(moved)):
        assert torch.equal(x, y), "not deterministic"
        torch.testing.assert_close(
            z[:1], x[:1], atol=1e-5, rtol=1e-5, msg="item 0 depends on item 1's matrix"
        )
    weights = [torch.randn(x.shape, generator=gen(6), dtype=x.dtype) for x in token_tensors(out)]
    sum((x * w).sum() for x, w in zip(token_tensors(out), weights)).backward()
    assert tokens.tok0.grad is not None and tokens.tok1.grad is not None, "tokens detached"
    missing = [n for n, p in emb.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, f"parameters without a gradient: {missing}"
    assert all(bool(torch.isfinite(p.grad).all()) for p in emb.parameters() if p.grad is not None)


@pytest.mark.parametrize("name", EMBEDDING_NAMES)
def test_every_embedding_keeps_its_contract(name):
    check_embedding(name)


class _UnusedParameter(nn.Module):
    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.mass = nn.Linear(1, d_model)
        self.unused = nn.Linear(d_model, d_model)

    def forward(self, p_t, cond, tokens):
        return drp.Tokens(tokens.tok0 + self.mass(p_t.sum(-1, keepdim=True)), tokens.tok1)


class _MixesTheBatch(_UnusedParameter):
    def forward(self, p_t, cond, tokens):
        mass = self.mass(p_t.sum(-1, keepdim=True)) + self.unused(tokens.tok0)
        return drp.Tokens(tokens.tok0 + mass.mean(0, keepdim=True), tokens.tok1)


class _DetachesTheTokens(_UnusedParameter):
    def forward(self, p_t, cond, tokens):
        mass = self.mass(p_t.sum(-1, keepdim=True)) + self.unused(tokens.tok0.detach())
        return drp.Tokens(tokens.tok0.detach() + mass, tokens.tok1.detach())


@pytest.mark.parametrize(
    ("broken", "caught"),
    controls(
        (_UnusedParameter, "parameters without a gradient: ['unused.weight', 'unused.bias']"),
        (_MixesTheBatch, "item 0 depends on item 1's matrix"),
        (_DetachesTheTokens, "tokens detached"),
    ),
)
def test_negative_control_broken_embeddings_fail_the_contract(broken, caught, temporarily):
    temporarily(drp.EMBEDDINGS, "contract_broken", broken)
    assert embedding_home("contract_broken") == "generic"
    with pytest.raises(AssertionError, match=re.escape(caught)):
        check_embedding("contract_broken")


# ----- losses -----------------------------------------------------------------------------------
def loss_inputs(dtype=F64) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """pred in (0, 1) and a 0/1 partial permutation target, (2, 5, 4); item 1 has a padded row
    and a padded column that both hold true matches."""
    pred = torch.rand(2, 5, 4, generator=gen(0), dtype=F64).clamp(0.02, 0.98).to(dtype)
    target = torch.zeros(2, 5, 4, dtype=dtype)
    target[:, [0, 1, 2, 3], [1, 3, 0, 2]] = 1.0
    mask0 = torch.ones(2, 5, dtype=torch.bool)
    mask1 = torch.ones(2, 4, dtype=torch.bool)
    mask0[1, 0] = False
    mask1[1, 2] = False
    return pred, target, mask0, mask1


def check_loss(fn: Callable) -> None:
    pred, target, mask0, mask1 = loss_inputs()
    watched = {"pred": pred, "target": target, "mask0": mask0, "mask1": mask1}
    before = {k: v.clone() for k, v in watched.items()}
    loss = fn(pred, target, mask0, mask1)
    assert_untouched(before, watched)
    assert isinstance(loss, Tensor) and loss.shape == () and loss.dtype == F64
    assert bool(torch.isfinite(loss)) and float(loss) >= 0, f"loss {float(loss)}: not >= 0"
    low = fn(pred.float(), target.float(), mask0, mask1)
    assert low.dtype == torch.float32 and bool(torch.isfinite(low))
    perfect = fn(target.clone(), target, mask0, mask1)
    assert float(perfect) <= float(loss) and float(perfect) < 1e-3, "not minimal at the target"
    # entries outside mask0 x mask1 do not count: change them and the loss stays
    valid = mask0[:, :, None] & mask1[:, None, :]
    noise = torch.rand(pred.shape, generator=gen(1), dtype=F64).clamp(0.02, 0.98)
    pred2 = torch.where(valid, pred, noise)
    target2 = torch.where(valid, target, 1.0 - target)
    masked = fn(pred2, target2, mask0, mask1)
    torch.testing.assert_close(masked, loss, rtol=1e-12, atol=1e-12, msg="masked entries count")
    torch.testing.assert_close(fn(pred, target.bool(), mask0, mask1), loss, msg="bool target")
    grad_in = pred.clone().requires_grad_(True)
    graph = fn(grad_in, target, mask0, mask1)
    assert graph.requires_grad, "the loss is not connected to pred"
    graph.backward()
    assert grad_in.grad is not None and bool(torch.isfinite(grad_in.grad).all())
    assert bool((grad_in.grad[~valid] == 0).all()), "a gradient at masked entries"
    assert bool((grad_in.grad[valid] != 0).any()), "no gradient at valid entries"
    none_valid = torch.zeros_like(mask0)
    grad_in = pred.clone().requires_grad_(True)
    empty = fn(grad_in, target, none_valid, mask1)
    assert bool(torch.isfinite(empty)) and empty.requires_grad, "not connected without entries"
    empty.backward()


@pytest.mark.parametrize("name", LOSS_NAMES)
def test_every_loss_keeps_its_contract(name):
    check_loss(drp.LOSSES.get(name))


def _bce(pred, target, mask0=None, mask1=None):
    return nn.functional.binary_cross_entropy(pred, target.to(pred.dtype))


def _masked_bce(pred, target, mask0=None, mask1=None):
    valid = (mask0[:, :, None] & mask1[:, None, :]).to(pred.dtype)
    bce = nn.functional.binary_cross_entropy(pred, target.to(pred.dtype), reduction="none")
    return (bce * valid).sum() / valid.sum().clamp_min(1.0)


def _negative(pred, target, mask0=None, mask1=None):
    return -_masked_bce(pred, target, mask0, mask1)


def _detached(pred, target, mask0=None, mask1=None):
    return _masked_bce(pred.detach(), target, mask0, mask1)


def test_negative_control_a_loss_with_the_contract_passes(temporarily):
    check_loss(temporarily(drp.LOSSES, "contract_masked_bce", _masked_bce))


@pytest.mark.parametrize(
    ("broken", "caught"),
    controls(
        (_bce, "masked entries count"),
        (_negative, "not >= 0"),
        (_detached, "the loss is not connected to pred"),
    ),
)
def test_negative_control_broken_losses_fail_the_contract(broken, caught, temporarily):
    fn = temporarily(drp.LOSSES, "contract_broken", broken)
    with pytest.raises(AssertionError, match=re.escape(caught)):
        check_loss(fn)


# ----- scorers ----------------------------------------------------------------------------------
#: The head a scorer that no head uses by default belongs to.
SCORER_HOMES = {"rigid_fitness": "rigid3d", "flow_fitness": "deformable3d"}


def scorer_home(name: str) -> str:
    for head in DENOISER_NAMES:
        if getattr(drp.DENOISERS.get(head).config_class(), "scorer", None) == name:
            return head
    return SCORER_HOMES.get(name, "rigid3d")  # plug-ins: the richest condition


def scorer_case(name: str) -> tuple[nn.Module, drp.MatchingCondition, Tensor, Tensor]:
    """(head, condition, matrix of the true matches, matrix of wrong matches) for ``name``.

    With 3D positions on both sides, side 1 is a rigid motion of side 0 (row i matches column
    i, i < N) and the views are denser clouds around the superpoints, moved alike.
    """
    torch.manual_seed(0)
    head = drp.create_denoiser(scorer_home(name), n_layers=2).eval()
    cond = head.example_condition(generator=gen(1))
    B, M, N = cond.shape
    if all(p is not None and p.shape[-1] == 3 for p in (cond.pos0, cond.pos1)):
        angle = 0.5
        c, s = math.cos(angle), math.sin(angle)
        R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=cond.dtype)
        t = torch.tensor([0.1, -0.2, 0.05], dtype=cond.dtype)
        pos1 = cond.pos0[:, :N] @ R.T + t
        g = gen(2)
        sources = [
            cond.pos0[b].repeat(4, 1) + 0.01 * torch.randn(4 * M, 3, generator=g, dtype=cond.dtype)
            for b in range(B)
        ]
        targets = [src @ R.T + t for src in sources]
        views = drp.Views(tuple(sources), tuple(targets))
        cond = dataclasses.replace(cond, pos1=pos1, views=views)
    logits = 0.5 * torch.randn(B, M, N, generator=gen(3), dtype=cond.dtype)
    true = logits.clone()
    true[:, torch.arange(N), torch.arange(N)] += 6.0
    wrong = logits.clone()
    wrong[:, torch.arange(N), torch.arange(N).roll(1)] += 6.0
    project = [drp.softmax(x, cond.mask0, cond.mask1).to(cond.dtype) for x in (true, wrong)]
    return head, cond, project[0], project[1]


def split_scores(value: Any, batch: int) -> tuple[Tensor, dict]:
    """A scorer's result as (scores, extras): it returns scores or ``(scores, extras)``, extras
    a dict (or None) of tensors with one entry per item."""
    extras: dict = {}
    if isinstance(value, tuple):
        assert len(value) == 2, "a scorer returns scores or (scores, extras)"
        value, extras = value[0], value[1] if value[1] is not None else {}
        assert isinstance(extras, Mapping), "extras must be a dict"
        for key, extra in extras.items():
            assert isinstance(extra, Tensor) and extra.dim() >= 1, f"extras[{key!r}]: no tensor"
            assert extra.shape[0] == batch, f"extras[{key!r}]: not one entry per item"
    assert isinstance(value, Tensor) and value.is_floating_point(), "scores: no float tensor"
    return value, dict(extras)


def check_scorer(fn: Callable, head, cond, true: Tensor, wrong: Tensor) -> None:
    """The scorer called as ``sample`` calls it: ``fn(matrix, cond, *, threshold)``."""
    B, M, _ = cond.shape
    threshold = head.config.x0_threshold
    watched = {"matrix": true, **{f: getattr(cond, f) for f in ("feats0", "pos0", "pos1")}}
    watched = {k: v for k, v in watched.items() if isinstance(v, Tensor)}
    before = {k: v.clone() for k, v in watched.items()}
    rng = torch.random.get_rng_state()
    scores, extras = split_scores(fn(true, cond, threshold=threshold), B)
    assert torch.equal(torch.random.get_rng_state(), rng), "the global random stream moved"
    assert_untouched(before, watched)
    assert scores.shape == (B,), f"expected one score per item {(B,)}, got {tuple(scores.shape)}"
    assert bool(torch.isfinite(scores).all()), f"scores not finite: {scores}"
    again, extras_again = split_scores(fn(true, cond, threshold=threshold), B)
    assert torch.equal(again, scores), "not deterministic"
    assert sorted(extras_again) == sorted(extras), "not deterministic"
    for key, extra in extras.items():
        assert torch.equal(extras_again[key], extra), f"extras[{key!r}]: not deterministic"
    worse, _ = split_scores(fn(wrong, cond, threshold=threshold), B)
    assert bool((scores >= worse).all()), "wrong matches score above the true ones"
    params = inspect.signature(fn).parameters.values()
    if any(p.name == "rows" or p.kind is p.VAR_KEYWORD for p in params):
        per_row, _ = split_scores(fn(true, cond, threshold=threshold, rows=True), B)
        assert per_row.shape == (B, M) and bool(torch.isfinite(per_row).all())


def check_scorer_in_sample(name: str, head, cond) -> None:
    """``sample(num_samples=2)`` with the scorer: (B, 2) finite scores, repeatable."""
    B = cond.batch_size
    fn = drp.SCORERS.get(name)
    params = inspect.signature(fn).parameters
    combines = ["best"] + (["rows"] if "rows" in params else [])
    for combine in combines:
        runs = [
            head.sample(cond, 1, num_samples=2, scorer=name, combine=combine, generator=gen(7))
            for _ in range(2)
        ]
        assert runs[0].scores.shape == (B, 2) and bool(torch.isfinite(runs[0].scores).all())
        assert runs[0].matrix.shape == cond.shape
        assert torch.equal(runs[0].scores, runs[1].scores)
        assert torch.equal(runs[0].matrix, runs[1].matrix)
        extras = getattr(runs[0], "extras", None)  # the chosen chain's extras, when returned
        for key, extra in (extras or {}).items():
            assert isinstance(extra, Tensor) and extra.shape[0] == B, key
            assert torch.equal(runs[1].extras[key], extra), key


@pytest.mark.parametrize("name", SCORER_NAMES)
def test_every_scorer_keeps_its_contract(name):
    head, cond, true, wrong = scorer_case(name)
    check_scorer(drp.SCORERS.get(name), head, cond, true, wrong)
    check_scorer_in_sample(name, head, cond)


def _with_extras(matrix, cond, *, threshold=0.1):
    scores = drp.SCORERS.get("confidence")(matrix, cond, threshold=threshold)
    hard = drp.mutual_max_mask(matrix, cond.mask0, cond.mask1, threshold)
    return scores, {"count": hard.sum((1, 2)), "hard": hard}


def test_negative_control_a_scorer_with_extras_passes(temporarily):
    fn = temporarily(drp.SCORERS, "contract_with_extras", _with_extras)
    check_scorer(fn, *scorer_case("contract_with_extras"))


def _uses_the_global_stream(matrix, cond, *, threshold=0.1):
    return torch.rand(matrix.shape[0], dtype=matrix.dtype)


def _one_score_per_entry(matrix, cond, *, threshold=0.1):
    return matrix.sum(-1)


def _nan_on_padded_items(matrix, cond, *, threshold=0.1):
    return matrix.sum((1, 2)) / (~cond.mask0).sum(-1).to(matrix.dtype) * 0.0


def _prefers_wrong_matches(matrix, cond, *, threshold=0.1):
    return -drp.SCORERS.get("confidence")(matrix, cond, threshold=threshold)


def _extras_not_per_item(matrix, cond, *, threshold=0.1):
    return matrix.sum((1, 2)), {"pose": torch.eye(4)}


@pytest.mark.parametrize(
    ("broken", "caught"),
    controls(
        (_uses_the_global_stream, "the global random stream moved"),
        (_one_score_per_entry, "expected one score per item (2,), got (2, 6)"),
        (_nan_on_padded_items, "scores not finite"),
        (_prefers_wrong_matches, "wrong matches score above the true ones"),
        (_extras_not_per_item, "extras['pose']: not one entry per item"),
    ),
)
def test_negative_control_broken_scorers_fail_the_contract(broken, caught, temporarily):
    fn = temporarily(drp.SCORERS, "contract_broken", broken)
    with pytest.raises(AssertionError, match=re.escape(caught)):
        check_scorer(fn, *scorer_case("contract_broken"))


# ----- denoisers (what test_contracts.py does not cover) --------------------------------------
#: config field -> the registry its value names.
REFERENCES = {
    "projection": drp.PROJECTIONS,
    "input_projection": drp.PROJECTIONS,
    "embedding": drp.EMBEDDINGS,
    "loss": drp.LOSSES,
    "scorer": drp.SCORERS,
}


def check_config(cfg: Any) -> None:
    text = cfg.to_json()
    assert sorted(json.loads(text)) == sorted(f.name for f in dataclasses.fields(cfg))
    again = type(cfg).from_json(text)
    assert type(again) is type(cfg) and again == cfg, "the JSON round trip changed the config"
    assert again.to_json() == text


def check_denoiser(name: str) -> None:
    cls = drp.DENOISERS.get(name)
    cfg = cls.config_class()
    for field, registry in REFERENCES.items():
        if hasattr(cfg, field):
            assert getattr(cfg, field) in registry, f"{field}={getattr(cfg, field)!r}"
    check_config(cfg)
    changed = cfg.replace(n_layers=2, x0_threshold=0.3, scorer_options={"radius": 0.5})
    check_config(changed)
    head = drp.create_denoiser(name, config=changed)
    assert type(head) is cls and type(head.config) is cls.config_class and head.config == changed
    with pytest.raises(ValueError, match="did you mean 'n_layers'"):
        drp.create_denoiser(name, n_layer=2)


@pytest.mark.parametrize("name", DENOISER_NAMES)
def test_every_denoiser_config_round_trips_and_names_registered_parts(name):
    check_denoiser(name)


def test_negative_control_a_config_that_loses_a_tuple_fails(temporarily):
    generic = drp.DENOISERS.get("generic")

    @dataclasses.dataclass(frozen=True)
    class GridConfig(generic.config_class):
        grid: Optional[tuple] = dataclasses.field(default_factory=lambda: (4, 4))

    class GridDenoiser(generic):
        config_class = GridConfig

    temporarily(drp.DENOISERS, "contract_broken", GridDenoiser)
    with pytest.raises(AssertionError, match="round trip"):
        check_denoiser("contract_broken")


# ----- adapters (what test_contracts.py does not cover) ---------------------------------------
def _eloftr_hosts() -> list[nn.Module]:
    import eloftr_standin  # tests/support is on sys.path (pyproject: pythonpath)

    from diffreg_plugin.hosts.eloftr import ELoFTRHost

    return [
        eloftr_standin.LoFTR(eloftr_standin.make_config()),
        ELoFTRHost(backbone="tiny", d_model=32, n_heads=2, n_layers=0, fine_dim=16,
                   fine_heads=2, fine_layers=0),
    ]  # fmt: skip


def _lepard_hosts() -> list[nn.Module]:
    import lepard_standin

    from diffreg_plugin.hosts.lepard import LepardHost, LepardHostConfig

    return [
        lepard_standin.build_standin()[0],
        LepardHost(LepardHostConfig(d_model=48, n_heads=4, n_layers=2)),
    ]


def _matr2d3d_hosts() -> list[nn.Module]:
    import matr2d3d_standin

    from diffreg_plugin.hosts.matr2d3d import Matr2D3DHost

    return [
        matr2d3d_standin.build_standin()[0],
        Matr2D3DHost(d_model=32, fine_dim=16, n_layers=2, img_grid=(6, 8), num_levels=2, knn=16,
                     pcd_num_points_in_patch=32, num_correspondences=8),
    ]  # fmt: skip


def _kornia_loftr_hosts() -> list[nn.Module]:
    kornia_feature = pytest.importorskip("kornia.feature")
    return [kornia_feature.LoFTR(pretrained=None)]  # random weights, no download


def _lightglue_hosts() -> list[nn.Module]:
    kornia_feature = pytest.importorskip("kornia.feature")
    return [
        kornia_feature.LightGlue(
            features=None, n_layers=2, depth_confidence=-1, width_confidence=-1
        )
    ]


def _generic_hosts() -> list[nn.Module]:
    import toy_hosts

    return [toy_hosts.DictHost()]


#: adapter -> (its options, the hosts its docstring names: the upstream interface's stand-in in
#: tests/support and the reference host the product ships, or the real class).
DOCUMENTED_HOSTS: dict[str, tuple[dict, Callable[[], list]]] = {
    "eloftr": ({}, _eloftr_hosts),
    "lepard": ({}, _lepard_hosts),
    "matr2d3d": ({}, _matr2d3d_hosts),
    "kornia_loftr": ({}, _kornia_loftr_hosts),
    "lightglue": ({}, _lightglue_hosts),
    "generic": ({"tap": "matcher", "extract": lambda *args: None}, _generic_hosts),
}


def hook_count(host: nn.Module) -> int:
    return sum(
        len(m._forward_hooks) + len(m._forward_pre_hooks) for m in host.modules()
    )  # fmt: skip


def check_adapter_on_host(adapter: Any, host: nn.Module) -> None:
    state = {k: v.clone() for k, v in host.state_dict().items()}
    hooks = hook_count(host)
    adapter.check_host(host)
    modules = dict(host.named_modules())
    for tap in (*adapter.taps, *adapter.input_taps):
        assert tap in modules, f"tap {tap!r} is no submodule of {type(host).__name__}"
    drp.wrap(host, adapter, drp.create_denoiser("generic", n_layers=2))
    assert drp.is_wrapped(host) and hook_count(host) > hooks
    drp.unwrap(host)
    assert not drp.is_wrapped(host) and hook_count(host) == hooks
    after = host.state_dict()
    assert list(after) == list(state)
    assert_untouched(state, after)


@pytest.mark.parametrize("name", ADAPTER_NAMES)
def test_every_adapter_attaches_to_its_documented_hosts(name):
    if name not in DOCUMENTED_HOSTS:
        if drp.list_plugins()["adapters"][name] != BUILTIN:
            pytest.skip(f"third-party adapter {name!r}: its hosts are not known here")
        pytest.fail(f"built-in adapter {name!r}: add its documented hosts to DOCUMENTED_HOSTS")
    options, hosts = DOCUMENTED_HOSTS[name]
    torch.manual_seed(0)
    for host in hosts():
        check_adapter_on_host(drp.ADAPTERS.get(name)(**options), host)


def test_negative_control_an_adapter_with_a_missing_tap_fails(temporarily):
    eloftr = drp.ADAPTERS.get("eloftr")

    class LaxAdapter(eloftr):
        """Also taps a fine stage the host does not have, and checks nothing."""

        def __init__(self) -> None:
            super().__init__()
            self.taps = (*self.taps, "fine_matching_v2")

        def check_host(self, host: nn.Module) -> None:
            pass

    cls = temporarily(drp.ADAPTERS, "contract_broken", LaxAdapter)
    host = _eloftr_hosts()[0]
    with pytest.raises(AssertionError, match="fine_matching_v2"):
        check_adapter_on_host(cls(), host)
