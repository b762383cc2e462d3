"""Contract tests over every registered name: a new head or adapter is covered automatically.

Every denoiser builds with its defaults and, on its own ``example_condition``, runs ``forward``,
``training_loss`` (a gradient for every parameter, as DDP needs), ``sample`` (with several
chains), a checkpoint round trip and the tensor-only export module; ``torch.export`` itself is
slow and runs with ``-m slow``. Every adapter rejects a host without its tap with a clear error.
"""

from __future__ import annotations

import inspect

import pytest
import torch

import diffreg_plugin as drp
from diffreg_plugin import export as X
from diffreg_plugin.adapter import HostCheckError
from diffreg_plugin.checkpoint import load_head, save_head

DENOISER_NAMES = drp.DENOISERS.names()
ADAPTER_NAMES = drp.ADAPTERS.names()


def build(name: str):
    torch.manual_seed(0)
    head = drp.create_denoiser(name).eval()
    cond = head.example_condition(generator=torch.Generator().manual_seed(1))
    return head, cond


def noisy(cond, seed=2):
    g = torch.Generator().manual_seed(seed)
    B = cond.batch_size
    return torch.randn(*cond.shape, generator=g), torch.randint(0, 1000, (B,), generator=g)


@pytest.mark.parametrize("name", DENOISER_NAMES)
def test_every_denoiser_steps_trains_and_samples(name):
    head, cond = build(name)
    x_t, t = noisy(cond)
    out = head(x_t, t, cond)
    assert out.matrix.shape == cond.shape and torch.isfinite(out.matrix).all()
    assert (out.matrix[~cond.pair_mask] == 0).all()
    target = torch.zeros(cond.shape)
    target[:, 0, 0] = target[:, 1, 2] = 1.0
    head.train()
    loss = head.training_loss(cond, target, generator=torch.Generator().manual_seed(3)).loss
    loss.backward()
    missing = [n for n, p in head.named_parameters() if p.requires_grad and p.grad is None]
    assert torch.isfinite(loss) and not missing, missing
    head.eval()
    sample = head.sample(cond, 2, num_samples=2, generator=torch.Generator().manual_seed(4))
    assert sample.matrix.shape == cond.shape and sample.scores.shape == (cond.batch_size, 2)
    assert torch.isfinite(sample.matrix).all() and (sample.agreement <= 1).all()


@pytest.mark.parametrize("name", DENOISER_NAMES)
def test_every_denoiser_round_trips_a_checkpoint_and_its_export_module(name, tmp_path):
    head, cond = build(name)
    x_t, t = noisy(cond)
    path = save_head(head, tmp_path / f"{name}.pt")
    again = load_head(path)
    assert type(again) is type(head) and again.config == head.config
    with torch.no_grad():
        assert torch.equal(again(x_t, t, cond).matrix, head(x_t, t, cond).matrix)
        step = X.DenoiseStep(head, extras=dict(cond.extras))
        assert torch.equal(
            step(x_t, t, cond.feats0, cond.feats1, cond.mask0, cond.mask1, cond.pos0, cond.pos1),
            head(x_t, t, cond).matrix,
        )


@pytest.mark.slow
@pytest.mark.parametrize("name", DENOISER_NAMES)
def test_every_denoiser_exports_one_step(name):
    head, cond = build(name)
    x_t, t = noisy(cond)
    inputs = dict(x_t=x_t, t=t, feats0=cond.feats0, feats1=cond.feats1, mask0=cond.mask0,
                  mask1=cond.mask1, pos0=cond.pos0, pos1=cond.pos1)  # fmt: skip
    step = X.DenoiseStep(head, extras=dict(cond.extras))
    # non-strict tracing (not a state-dict load), as export_denoise_step does
    program = torch.export.export(step, (), kwargs=inputs, strict=False)
    with torch.no_grad():
        torch.testing.assert_close(program.module()(**inputs), step(**inputs))


def make_adapter(name: str):
    """The adapter with its defaults; required arguments (the generic adapter's user
    callables) get placeholders."""
    cls = drp.ADAPTERS.get(name)
    required = {
        p.name: (lambda *args: None) if p.name != "tap" else "matcher"
        for p in inspect.signature(cls).parameters.values()
        if p.default is inspect.Parameter.empty and p.kind is p.POSITIONAL_OR_KEYWORD
    }
    return cls(**required)


@pytest.mark.parametrize("name", ADAPTER_NAMES)
def test_every_adapter_rejects_a_host_without_its_tap(name):
    adapter = make_adapter(name)
    with pytest.raises(HostCheckError, match=f"{name} adapter.*no submodule"):
        adapter.check_host(torch.nn.Linear(2, 2))
    with pytest.raises(HostCheckError):
        drp.wrap(torch.nn.Linear(2, 2), adapter, drp.create_denoiser("generic"))
