"""An MLP variational auto-encoder of LIDAR observations, shared with DreamerV3's observation model.

The *vision* model of World Models (Ha & Schmidhuber 2018) and DreamerV3's observation encoder/decoder
(Hafner et al. 2023, https://arxiv.org/abs/2301.04104) are the same three parts:

    observation --symlog--> MLP encoder --> embedding --> latent distribution --> sample --> MLP decoder --> observation

In DreamerV3 the latent distribution is the RSSM's categorical posterior ``q(z_t | h_t, e_t)`` and its KL term is
taken against the learned prior (``DreamerV3ModelLoss``); here, standalone, it is ``num_categoricals`` categoricals of
``num_classes`` classes each, read from the embedding alone, with a KL to the uniform prior. Both use the same
builders (:func:`build_observation_encoder`, :func:`build_observation_decoder`), so a network pretrained here has
the layer shapes of the world model's (the decoder's input is the latent here and ``[state, belief]`` there).

Symlog (``sign(x) * log(1 + |x|)``, DreamerV3 Sec. 3) squashes the input and is the decoder's target space, so the
reconstruction error is a squared error in symlog space, summed over features, as in ``DreamerV3ModelLoss``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import DreamerV3MLP
from torchrl.objectives import LossModule
from torchrl.objectives.dreamer_v3 import symexp, symlog

__all__ = [
    "build_observation_encoder",
    "build_observation_decoder",
    "straight_through_categorical",
    "MLPVAE",
    "MLPVAELoss",
]


def build_observation_encoder(
    obs_dim: int, *, depth: int, num_cells: int, norm_eps: float = 1e-4
) -> DreamerV3MLP:
    """The MLP encoder of a symlog-squashed observation: ``depth`` x (Linear -> RMSNorm -> SiLU), no output head.

    Its output (the embedding) has ``num_cells`` features. DreamerV3's vector encoder has no projection after the
    last hidden layer (TorchRL's ``sota-implementations/dreamer_v3``, ``out_features=None``).
    """
    if obs_dim < 1 or depth < 1 or num_cells < 1:
        raise ValueError(f"obs_dim, depth and num_cells must be >= 1, got {obs_dim}, {depth}, {num_cells}")
    return DreamerV3MLP(obs_dim, None, depth=depth, num_cells=num_cells, norm_eps=norm_eps)


def build_observation_decoder(
    in_features: int, obs_dim: int, *, depth: int, num_cells: int, norm_eps: float = 1e-4
) -> DreamerV3MLP:
    """The MLP decoder: ``depth`` hidden layers and a linear head predicting the observation in symlog space."""
    if in_features < 1 or obs_dim < 1 or depth < 1 or num_cells < 1:
        raise ValueError(
            "in_features, obs_dim, depth and num_cells must be >= 1, "
            f"got {in_features}, {obs_dim}, {depth}, {num_cells}"
        )
    return DreamerV3MLP(in_features, obs_dim, depth=depth, num_cells=num_cells, norm_eps=norm_eps)


def unimix_probs(logits: torch.Tensor, unimix: float) -> torch.Tensor:
    """Softmax over the last dim mixed with ``unimix`` of the uniform distribution (DreamerV3 Sec. 3, 1 %)."""
    probs = logits.softmax(-1)
    return (1.0 - unimix) * probs + unimix / logits.shape[-1] if unimix else probs


def straight_through_categorical(logits: torch.Tensor, unimix: float = 0.0) -> torch.Tensor:
    """One-hot sample of each categorical with straight-through gradients (Bengio et al. 2013; DreamerV2/V3).

    ``logits``: ``[..., num_categoricals, num_classes]``; returns the same shape. Forward: a hard one-hot sample;
    backward: the gradient of the (unimix-mixed) probabilities.
    """
    probs = unimix_probs(logits, unimix)
    index = torch.multinomial(probs.reshape(-1, probs.shape[-1]), 1).reshape(*probs.shape[:-1], 1)
    one_hot = torch.zeros_like(probs).scatter_(-1, index, 1.0)
    return probs + (one_hot - probs).detach()


class MLPVAE(TensorDictModuleBase):
    """A categorical-latent MLP-VAE of flat observations (e.g. LIDAR scans), as a TensorDict module.

    Args:
        obs_dim: observation features (for the LIDAR env: ``beams + 4``).
        num_categoricals, num_classes: latent shape ``C x K`` (DreamerV3's stochastic state; 16 x 16 in the study).
        encoder_depth, encoder_cells: encoder MLP (:func:`build_observation_encoder`).
        decoder_depth, decoder_cells: decoder MLP (:func:`build_observation_decoder`).
        unimix: uniform mixture of the latent categoricals (DreamerV3: 0.01).
        observation_key: the input key.

    Keys (read -> written; every written key is a sibling of ``observation_key``'s leaf name):
        ``observation`` [*B, obs_dim]  ->
        ``symlog_observation`` [*B, obs_dim] (the squashed input, the decoder's target),
        ``embedding`` [*B, encoder_cells], ``latent_logits`` [*B, C, K], ``latent`` [*B, C*K] (one-hot sample,
        straight-through), ``reco_symlog_observation`` [*B, obs_dim] and ``reco_observation`` (its ``symexp``).

    Example:
        >>> vae = MLPVAE(14, num_categoricals=4, num_classes=4, encoder_depth=2, encoder_cells=32,
        ...              decoder_depth=2, decoder_cells=32)
        >>> td = vae(TensorDict(observation=torch.rand(8, 14), batch_size=[8]))
        >>> td["reco_observation"].shape, td["latent"].shape
        (torch.Size([8, 14]), torch.Size([8, 16]))
        >>> losses = MLPVAELoss(vae)(td)   # loss_reco, loss_kl
    """

    def __init__(
        self,
        obs_dim: int,
        *,
        num_categoricals: int = 16,
        num_classes: int = 16,
        encoder_depth: int = 5,
        encoder_cells: int = 512,
        decoder_depth: int = 5,
        decoder_cells: int = 512,
        unimix: float = 0.01,
        norm_eps: float = 1e-4,
        observation_key: NestedKey = "observation",
    ):
        super().__init__()
        if not 0.0 <= unimix < 1.0:
            raise ValueError(f"unimix must be in [0, 1), got {unimix}")
        if num_categoricals < 1 or num_classes < 2:
            raise ValueError(
                f"num_categoricals must be >= 1 and num_classes >= 2, got {num_categoricals}, {num_classes}"
            )
        self.obs_dim, self.num_categoricals, self.num_classes = obs_dim, num_categoricals, num_classes
        self.unimix = unimix
        self.encoder = build_observation_encoder(
            obs_dim, depth=encoder_depth, num_cells=encoder_cells, norm_eps=norm_eps
        )
        # The posterior head of RSSMPosteriorV3 without the belief input: embedding -> C*K logits.
        self.latent_head = nn.Linear(encoder_cells, num_categoricals * num_classes)
        self.decoder = build_observation_decoder(
            num_categoricals * num_classes, obs_dim, depth=decoder_depth, num_cells=decoder_cells, norm_eps=norm_eps
        )
        # outputs are siblings of the observation: ("next", "observation") -> ("next", "latent"), ...
        prefix = tuple(observation_key[:-1]) if isinstance(observation_key, tuple) else ()
        names = ("symlog_observation", "embedding", "latent_logits", "latent", "reco_symlog_observation",
                 "reco_observation")
        self.observation_key = observation_key
        self.in_keys = [observation_key]
        self.out_keys = [(*prefix, name) if prefix else name for name in names]

    def encode(self, observation: torch.Tensor) -> torch.Tensor:
        """Latent logits ``[*B, C, K]`` of raw observations."""
        logits = self.latent_head(self.encoder(symlog(observation)))
        return logits.unflatten(-1, (self.num_categoricals, self.num_classes))

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """Raw-space reconstruction of flat latents ``[*B, C*K]``."""
        return symexp(self.decoder(latent))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get(self.observation_key)
        if observation.shape[-1] != self.obs_dim:
            raise ValueError(
                f"{self.observation_key!r} has {observation.shape[-1]} features, the VAE expects {self.obs_dim}"
            )
        symlog_obs = symlog(observation)
        embedding = self.encoder(symlog_obs)
        logits = self.latent_head(embedding).unflatten(-1, (self.num_categoricals, self.num_classes))
        latent = straight_through_categorical(logits, self.unimix).flatten(-2)
        reco_symlog = self.decoder(latent)
        for key, value in zip(self.out_keys, (symlog_obs, embedding, logits, latent, reco_symlog, symexp(reco_symlog))):
            tensordict.set(key, value)
        return tensordict


class MLPVAELoss(LossModule):
    """Reconstruction + KL loss of :class:`MLPVAE` (a beta-VAE with categorical latents and free bits).

    ``loss_reco``: squared error in symlog space, summed over features, averaged over the batch (as
    ``DreamerV3ModelLoss``'s reconstruction). ``loss_kl``: ``beta * max(free_bits, KL(q(z|x) || uniform))``, the KL
    summed over the categoricals (DreamerV3's free bits, 1 nat, clip the summed KL) and averaged over the batch.
    ``kl`` (detached, before clipping) is returned for logging. The objective is ``loss_reco + loss_kl``.

    Args:
        vae: the :class:`MLPVAE` (run by the loss when ``reco_symlog_observation`` is not in the input).
        beta: KL weight. Default 1.0.
        free_bits: KL floor in nats. Default 1.0.

    Keys (``set_keys`` renames them): ``symlog_observation``, ``reco_symlog_observation``, ``latent_logits``.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss.

        Attributes:
            symlog_observation: the target, ``symlog(observation)``.
            reco_symlog_observation: the decoder's prediction in symlog space.
            latent_logits: ``[*B, C, K]`` logits of the latent categoricals.
        """

        symlog_observation: NestedKey = "symlog_observation"
        reco_symlog_observation: NestedKey = "reco_symlog_observation"
        latent_logits: NestedKey = "latent_logits"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, vae: MLPVAE, *, beta: float = 1.0, free_bits: float = 1.0):
        super().__init__()
        if beta < 0 or free_bits < 0:
            raise ValueError(f"beta and free_bits must be >= 0, got {beta}, {free_bits}")
        self.vae, self.beta, self.free_bits = vae, beta, free_bits

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        if self.tensor_keys.reco_symlog_observation not in tensordict.keys(True):
            tensordict = self.vae(tensordict.copy())
        target = tensordict.get(self.tensor_keys.symlog_observation)
        prediction = tensordict.get(self.tensor_keys.reco_symlog_observation)
        reco = (target - prediction).pow(2).sum(-1).mean()
        logits = tensordict.get(self.tensor_keys.latent_logits)
        probs = unimix_probs(logits, self.vae.unimix)
        # KL(q || U) = sum_k q log q + log K, per categorical; summed over categoricals.
        kl = (probs * probs.log()).sum(-1).add(torch.log(torch.tensor(float(logits.shape[-1])))).sum(-1)
        loss_kl = self.beta * kl.clamp_min(self.free_bits).mean()
        return TensorDict(loss_reco=reco, loss_kl=loss_kl, kl=kl.mean().detach())
