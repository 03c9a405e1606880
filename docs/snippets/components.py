"""Two tb3nav parts on their own: the MLP-VAE and the DreamerV3 world model (tests/test_snippets.py runs this)."""
import torch
from tensordict import TensorDict

from tb3nav.modules.vae import MLPVAE, MLPVAELoss
from tb3nav.modules.world_model import WorldModelSizes, build_world_model

obs_dim, action_dim, batch, steps = 14, 2, 8, 5  # e.g. 10 LIDAR beams + goal distance, angle + previous action

# The VAE: encode a batch of observations into categorical latents, decode them, score the reconstruction.
vae = MLPVAE(obs_dim, num_categoricals=4, num_classes=4, encoder_depth=2, encoder_cells=32, decoder_depth=2,
             decoder_cells=32)
out = vae(TensorDict(observation=torch.rand(batch, obs_dim), batch_size=[batch]))
losses = MLPVAELoss(vae)(out)
(losses["loss_reco"] + losses["loss_kl"]).backward()  # one step of a VAE training loop, with any optimiser
print("latent", tuple(out["latent"].shape), "loss_reco", losses["loss_reco"].item(), "kl", losses["kl"].item())

# The world model: filter `steps` observed steps through the RSSM (posterior), then imagine 3 more with the prior.
sizes = WorldModelSizes(deter=64, hidden=64, stoch=4, classes=4, encoder_layers=2, encoder_units=64,
                        decoder_layers=2, decoder_units=64, head_units=64)
parts = build_world_model(obs_dim, action_dim, sizes)
is_init = torch.zeros(batch, steps, 1, dtype=torch.bool)
is_init[:, 0] = True  # each sequence starts from the zero state
sequence = TensorDict({"action": torch.rand(batch, steps, action_dim), "is_init": is_init,
                       "state": torch.zeros(batch, steps, sizes.state_dim),
                       "belief": torch.zeros(batch, steps, sizes.deter),
                       ("next", "observation"): torch.rand(batch, steps, obs_dim)}, [batch, steps])
model = parts.world_model(sequence)
print("reconstruction", tuple(model["next", "reco_observation"].shape), "reward", tuple(model["next", "reward"].shape))
state, belief = model["next", "state"][:, -1], model["next", "belief"][:, -1]
for _ in range(3):
    _, state, belief = parts.prior(state, belief, torch.rand(batch, action_dim))
print("imagined state", tuple(state.shape), "belief", tuple(belief.shape))
