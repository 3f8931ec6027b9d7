"""The fast update path (updates.make_update(fast=True)) against the reference path.

On fixed batches (at initialisation and after reference updates) the fast path's losses, logged
values and gradients equal the reference path's, for every gradient stage: TDSG's ψ, VAE and
policies, and each baseline. Tolerances, and what was measured on the tiny networks:
  fp32 fast path: losses and logged values rtol 1e-5 (measured ≤ 5e-7); each gradient tensor
    rtol 1e-4 plus atol 1e-5 × the stage's largest gradient entry; the whole gradient's relative
    error ≤ 1e-5 (measured ≤ 2e-6);
  bf16 matmuls (the default fast path): losses rtol 3e-2 (measured ≤ 1.2e-2: GCIVL's actor, whose
    AWR weight exp(10·A) amplifies value differences), whole gradient ≤ 6e-2 (measured ≤ 2.7e-2).
A seeded tiny run on the fast path, stopped and resumed, ends bit-identical to a straight run.
The networks are the tiny preset's (compiling costs the same at any size).
"""

from __future__ import annotations

import importlib

import pytest
import torch
from safetensors.torch import load_file
from tdsg_fixtures import maze_dataset

from tdsg_learning.data.sampling import GCDataset
from tdsg_learning.training import presets, rundir, trainer, updates

ENV = "pointmaze-umaze"
OPTS = dict(log_every=25, checkpoint_every=40, progress=False, tensorboard=False)
# Every method's gradient stages (hilp_plan trains hilp's stage; its one-shot stage draws no batch).
STAGES = {
    "tdsg": ("psi", "vae", "policies"),
    "gcbc": ("actor",),
    "gciql": ("gciql",),
    "gcivl": ("gcivl",),
    "hiql": ("hiql",),
    "hilp": ("hilp",),
}
TDSG_TINY = dict(subgoal_distance=4.0, subgoal_window=2.0, anchor_delta=2.0)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data():
    return maze_dataset(ENV, trajectories=12, steps=150, seed=0)


def _build(method: str, data, **overrides):
    agent = importlib.import_module(f"tdsg_learning.agents.{method}")
    extra = dict(TDSG_TINY) if method == "tdsg" else {}
    cfg = agent.config_for("tiny", ENV, **extra, **overrides)
    torch.manual_seed(0)
    gc = GCDataset(data.observations, data.actions, data.terminals, seed=0)
    nets = agent.build_networks(cfg, gc.obs_dim, gc.act_dim)
    return agent.stages(cfg, gc, nets), nets


def _flat(grads) -> torch.Tensor:
    return torch.cat([g.flatten() for g in grads if g is not None])


def test_presets_choose_the_path():
    from tdsg_learning.agents import gcbc, tdsg

    assert presets.scale("cpu").fast and presets.scale("paper").fast and not presets.scale("tiny").fast
    assert tdsg.config_for("cpu", ENV).fast and not tdsg.config_for("tiny", ENV).fast
    assert gcbc.config_for("demo", ENV).fast and not gcbc.config_for("tiny", ENV).fast


def test_fused_adam_step_is_torch_fused_adam_bit_for_bit():
    torch.manual_seed(0)
    shapes = [(3, 5), (7,), (2, 1, 4)]
    a = torch.nn.ParameterList([torch.randn(s) for s in shapes])
    b = torch.nn.ParameterList([p.detach().clone() for p in a])
    opt_a, opt_b = updates.adam(1e-2, a, fast=True), updates.adam(1e-2, b, fast=True)
    for _ in range(3):
        grads = [torch.randn(s) for s in shapes]
        for p, g in zip(a, grads, strict=True):
            p.grad = g.clone()
        opt_a.step()
        updates.fused_adam_step(opt_b, list(b), grads)
    for p, q in zip(a, b, strict=True):
        assert torch.equal(p, q)
    sa, sb = opt_a.state_dict(), opt_b.state_dict()
    for k in sa["state"]:
        for name in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(sa["state"][k][name], sb["state"][k][name]), name
    # Checkpoints load into either: the reference optimizer takes the fast one's state.
    ref = updates.adam(1e-2, b)
    ref.load_state_dict(opt_b.state_dict())


@pytest.mark.parametrize("method", sorted(STAGES))
def test_fast_losses_and_gradients_equal_the_reference(method, data):
    built = {
        "ref": _build(method, data, fast=False),
        "fp32": _build(method, data, fast=True, bf16_matmul=False),
        "bf16": _build(method, data, fast=True, bf16_matmul=True),
    }
    paths = {k: stages for k, (stages, _) in built.items()}
    seen = []
    for i, stage in enumerate(paths["ref"]):
        if stage.steps == 0:  # one-shot stages (h, subgoal table, anchors) run alike on every path
            for stages in paths.values():
                stages[i].run()
            continue
        seen.append(stage.name)
        assert isinstance(paths["fp32"][i].update, updates.Update)
        for _ in range(3):  # a batch at initialisation, then after each reference update
            batch = stage.sample()
            ref_loss, ref_info, ref_grads = stage.update.loss_and_grads(batch)
            scale = max(float(g.abs().max()) for g in ref_grads if g is not None)
            for path, rtol_loss, rtol_grad in (("fp32", 1e-5, 1e-5), ("bf16", 3e-2, 6e-2)):
                loss, info, grads = paths[path][i].update.loss_and_grads(batch)
                where = f"{method}/{stage.name}/{path}"
                torch.testing.assert_close(
                    loss, ref_loss, rtol=rtol_loss, atol=1e-6, msg=lambda m, w=where: f"{w}: {m}"
                )
                assert info.keys() == ref_info.keys(), where
                if path == "fp32":
                    for k in info:
                        torch.testing.assert_close(
                            info[k],
                            ref_info[k],
                            rtol=1e-5,
                            atol=1e-6,
                            msg=lambda m, w=f"{where} {k}": f"{w}: {m}",
                        )
                    for g, r in zip(grads, ref_grads, strict=True):
                        assert (g is None) == (r is None), where
                        if r is not None:
                            torch.testing.assert_close(
                                g, r, rtol=1e-4, atol=1e-5 * scale, msg=lambda m, w=where: f"{w}: {m}"
                            )
                err = float((_flat(grads) - _flat(ref_grads)).norm() / _flat(ref_grads).norm())
                assert err <= rtol_grad, (where, err)
            stage.update(batch)
            for path in ("fp32", "bf16"):  # the same weights everywhere again
                for name, net in built[path][1].items():
                    net.load_state_dict(built["ref"][1][name].state_dict())
    assert tuple(seen) == STAGES[method]


def _weights(run):
    return load_file(str(run / rundir.WEIGHTS))


@pytest.mark.parametrize("method", ["tdsg", "hiql"])
def test_fast_run_resumes_bit_identically(method, data, tmp_path):
    agent = importlib.import_module(f"tdsg_learning.agents.{method}")
    if method == "tdsg":
        cfg = agent.config_for("tiny", ENV, **TDSG_TINY, psi_steps=60, vae_steps=40, rl_steps=60, fast=True)
        stops = (50, 70)  # inside ψ (between checkpoints), then across the VAE into the policies
    else:
        cfg = agent.config_for("tiny", ENV, steps=100, fast=True)
        stops = (70,)
    straight = trainer.train(
        tmp_path / "a", agent, cfg, data, ENV, "tiny", options=trainer.TrainOptions(**OPTS)
    )
    b = tmp_path / "b"
    trainer.train(
        b, agent, cfg, data, ENV, "tiny", options=trainer.TrainOptions(**OPTS, stop_after=stops[0])
    )
    for stop in stops[1:]:
        opts = trainer.TrainOptions(**OPTS, stop_after=stop)
        trainer.train(b, agent, cfg, data, ENV, "tiny", resume=True, options=opts)
    trainer.train(b, agent, cfg, data, ENV, "tiny", resume=True, options=trainer.TrainOptions(**OPTS))
    wa, wb = _weights(straight), _weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
