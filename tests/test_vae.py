"""The MLP-VAE of LIDAR scans (tb3nav.modules.vae): keys, loss terms, set_keys, pretraining, sharing with DreamerV3."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives.dreamer_v3 import symlog

from tb3nav.modules.dreamer import DreamerV3, DreamerV3Config
from tb3nav.modules.vae import MLPVAE, MLPVAELoss, build_observation_decoder, build_observation_encoder

torch.set_num_threads(1)

SMALL = dict(num_categoricals=4, num_classes=8, encoder_depth=2, encoder_cells=64, decoder_depth=2, decoder_cells=64)


def lidar_like_scans(n: int, beams: int, generator: torch.Generator) -> torch.Tensor:
    """Scans from random poses in a 4 m x 4 m room with one round pillar (normalised to [0, 1] by the 3.5 m range),
    plus a random goal (distance, angle) and previous action: the LIDAR env's observation layout."""
    pos = torch.rand(n, 2, generator=generator) * 3.0 - 1.5
    yaw = torch.rand(n, 1, generator=generator) * 2 * math.pi
    angles = yaw + torch.linspace(0, 2 * math.pi, beams + 1)[:-1]
    direction = torch.stack([angles.cos(), angles.sin()], -1)  # [n, beams, 2]
    half = 2.0
    with torch.no_grad():
        # distance to the walls x = +-half, y = +-half along each ray
        t_wall = torch.where(direction > 0, (half - pos[:, None]) / direction, (-half - pos[:, None]) / direction)
        ranges = t_wall.clamp_min(0).nan_to_num(1e9).min(-1).values
        # pillar of radius 0.3 at the origin: solve |p + t d| = r
        b = (pos[:, None] * direction).sum(-1)
        c = (pos**2).sum(-1, keepdim=True) - 0.09
        disc = b**2 - c
        t_pillar = torch.where(disc > 0, -b - disc.clamp_min(0).sqrt(), torch.full_like(b, 1e9))
        ranges = torch.where(t_pillar > 0, torch.minimum(ranges, t_pillar), ranges)
    scan = (ranges.clamp(0.12, 3.5) / 3.5) + 0.01 * torch.randn(n, beams, generator=generator)
    goal = torch.stack([torch.rand(n, generator=generator), torch.rand(n, generator=generator) * 2 - 1], -1)
    prev = torch.stack([torch.rand(n, generator=generator), torch.rand(n, generator=generator) * 2 - 1], -1)
    return torch.cat([scan.clamp(0, 1), goal, prev], -1)


@pytest.mark.parametrize("beams", [10, 360])
def test_keys_and_shapes(beams):
    vae = MLPVAE(beams + 4, **SMALL)
    td = vae(TensorDict(observation=torch.rand(5, 3, beams + 4), batch_size=[5, 3]))
    assert td["symlog_observation"].shape == (5, 3, beams + 4)
    assert td["embedding"].shape == (5, 3, 64)
    assert td["latent_logits"].shape == (5, 3, 4, 8)
    assert td["latent"].shape == (5, 3, 32)
    # one-hot per categorical
    assert torch.equal(td["latent"].reshape(5, 3, 4, 8).sum(-1), torch.ones(5, 3, 4))
    assert td["reco_observation"].shape == (5, 3, beams + 4)
    assert torch.allclose(td["reco_observation"].sign(), td["reco_symlog_observation"].sign())
    with pytest.raises(ValueError, match="features"):
        vae(TensorDict(observation=torch.rand(2, beams + 5), batch_size=[2]))


def test_loss_terms_and_kl_golden_values():
    vae = MLPVAE(14, **SMALL, unimix=0.0)
    loss = MLPVAELoss(vae, beta=1.0, free_bits=0.0)
    target = torch.rand(6, 14)
    td = TensorDict(
        symlog_observation=target,
        reco_symlog_observation=target + 0.5,
        latent_logits=torch.zeros(6, 4, 8),  # uniform posterior: KL to the uniform prior is 0
        batch_size=[6],
    )
    out = loss(td)
    assert set(out.keys()) == {"loss_reco", "loss_kl", "kl"}
    assert out["loss_reco"].item() == pytest.approx(14 * 0.25, rel=1e-5)  # summed over features, mean over batch
    assert out["loss_kl"].item() == pytest.approx(0.0, abs=1e-6)
    # near one-hot posteriors: KL = log K per categorical, summed over the 4 categoricals
    td["latent_logits"] = torch.full((6, 4, 8), -30.0).index_fill_(-1, torch.tensor([0]), 30.0)
    assert loss(td)["loss_kl"].item() == pytest.approx(4 * math.log(8), rel=1e-4)
    # free bits clip the summed KL from below
    clipped = MLPVAELoss(vae, beta=0.5, free_bits=100.0)(td)
    assert clipped["loss_kl"].item() == pytest.approx(50.0)
    assert clipped["kl"].item() == pytest.approx(4 * math.log(8), rel=1e-4)


def test_set_keys_renames_inputs():
    vae = MLPVAE(14, **SMALL)
    loss = MLPVAELoss(vae)
    loss.set_keys(symlog_observation="target", reco_symlog_observation="prediction", latent_logits="logits")
    td = TensorDict(target=torch.zeros(3, 14), prediction=torch.ones(3, 14), logits=torch.zeros(3, 4, 8),
                    batch_size=[3])
    assert loss(td)["loss_reco"].item() == pytest.approx(14.0)
    # Without a prediction in the input the loss runs the VAE itself, and its gradient reaches the encoder.
    out = MLPVAELoss(vae)(TensorDict(observation=torch.rand(3, 14), batch_size=[3]))
    (out["loss_reco"] + out["loss_kl"]).backward()
    assert vae.encoder.model[0].weight.grad.abs().sum() > 0


def test_pretraining_on_lidar_like_scans_reduces_the_loss():
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(0)
    data = lidar_like_scans(2048, 36, generator)
    vae = MLPVAE(40, **{**SMALL, "num_categoricals": 8, "num_classes": 8})
    # A small beta: with beta = 1 the KL to the uniform prior outweighs the (symlog, [0, 1]-ranged) reconstruction
    # and the posterior collapses to the free-bits floor.
    loss_module = MLPVAELoss(vae, beta=0.01, free_bits=1.0)
    optimizer = torch.optim.Adam(vae.parameters(), lr=3e-3)
    history = []
    for step in range(250):
        batch = data[torch.randint(0, len(data), (128,), generator=generator)]
        losses = loss_module(TensorDict(observation=batch, batch_size=[128]))
        total = losses["loss_reco"] + losses["loss_kl"]
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        history.append(losses["loss_reco"].item())
    first, last = sum(history[:10]) / 10, sum(history[-10:]) / 10
    assert last < 0.2 * first, (first, last)
    # The latent carries information about held-out scans: better than predicting the data mean, and closer to
    # its own scan than to another one (the goal and previous-action features are i.i.d. noise: scans only).
    with torch.no_grad():
        test = lidar_like_scans(256, 36, generator)
        out = vae(TensorDict(observation=test, batch_size=[256]))
        target, reco = out["symlog_observation"][:, :36], out["reco_symlog_observation"][:, :36]
        own = (reco - target).pow(2).sum(-1)
        other = (reco - target.roll(1, 0)).pow(2).sum(-1)
        mean_predictor = (target - symlog(data[:, :36]).mean(0)).pow(2).sum(-1)
    assert own.mean() < 0.8 * mean_predictor.mean(), (own.mean(), mean_predictor.mean())
    assert (own < other).float().mean() > 0.75


def test_pretrained_encoder_and_decoder_load_into_dreamerv3():
    """The VAE and the world model build their MLPs with the same builders: a pretrained encoder is a drop-in."""
    cfg = DreamerV3Config(deter=16, hidden=16, stoch=4, classes=8, encoder_layers=2, encoder_units=64,
                          decoder_layers=2, decoder_units=64, head_layers=1, head_units=16, actor_layers=1,
                          actor_units=16, critic_layers=1, critic_units=16)
    agent = DreamerV3(cfg, obs_dim=14, action_spec=Bounded(torch.tensor([0.0, -1.0]), torch.tensor([1.0, 1.0]), (2,)))
    vae = MLPVAE(14, **SMALL)
    assert type(agent.parts.encoder) is type(vae.encoder) is type(build_observation_encoder(14, depth=1, num_cells=8))
    agent.parts.encoder.load_state_dict(vae.encoder.state_dict())
    assert torch.equal(agent.parts.encoder.model[0].weight, vae.encoder.model[0].weight)
    # the decoders differ only by their input (latent here, [state, belief] there)
    reference = build_observation_decoder(4 * 8 + 16, 14, depth=2, num_cells=64)
    assert {k: v.shape for k, v in agent.parts.decoder.state_dict().items()} == {
        k: v.shape for k, v in reference.state_dict().items()
    }
    with pytest.raises(ValueError, match="obs_dim"):
        build_observation_encoder(0, depth=1, num_cells=8)
