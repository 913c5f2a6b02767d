"""Soft Actor-Critic as PEBBLE uses it (pytorch_sac): tanh-Gaussian actor, twin critics, learned α."""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from learner.config import SACConfig
from learner.nets import EnsembleMLP
from learner.replay import Batch


class Actor(nn.Module):
    """obs → tanh-squashed diagonal Gaussian over actions in [-1, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig):
        super().__init__()
        layers: list[nn.Module] = []
        d = obs_dim
        for _ in range(cfg.hidden_depth):
            layers += [nn.Linear(d, cfg.hidden_dim), nn.ReLU()]
            d = cfg.hidden_dim
        layers.append(nn.Linear(d, 2 * act_dim))
        self.net = nn.Sequential(*layers)
        self.log_std_min, self.log_std_max = cfg.log_std_bounds

    def forward(self, obs: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample (reparameterised) actions and their log-probabilities: (B, A), (B, 1)."""
        mu, log_std = self.net(obs).chunk(2, dim=-1)
        log_std = torch.tanh(log_std)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (log_std + 1)
        if deterministic:
            return torch.tanh(mu), mu.new_zeros(obs.shape[0], 1)
        std = log_std.exp()
        u = mu + std * torch.randn_like(mu)
        a = torch.tanh(u)
        # log N(u; mu, std) minus the tanh Jacobian, in the numerically stable softplus form.
        log_prob = (-0.5 * ((u - mu) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        log_prob -= (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1, keepdim=True)
        return a, log_prob


class SAC:
    """The agent: ``act`` for rollouts, ``update`` for one gradient step on a replay batch."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig, seed: int, device: str = "cpu"):
        self.cfg = cfg
        self.device = torch.device(device)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        torch.manual_seed(seed)
        self.actor = Actor(obs_dim, act_dim, cfg).to(self.device)
        self.critic = EnsembleMLP(2, obs_dim + act_dim, 1, cfg.hidden_dim, cfg.hidden_depth).to(self.device)
        self.critic_target = EnsembleMLP(2, obs_dim + act_dim, 1, cfg.hidden_dim, cfg.hidden_depth).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.init_temperature), device=self.device, requires_grad=True)
        self.target_entropy = -float(act_dim)
        self._make_optimizers()
        self.updates = 0

    def _make_optimizers(self) -> None:
        # Fused Adam does the whole parameter update in one kernel per tensor group.
        kw = {"betas": self.cfg.betas, "fused": True}
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=self.cfg.lr, **kw)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=self.cfg.lr, **kw)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=self.cfg.alpha_lr, **kw)

    @property
    def alpha(self) -> torch.Tensor:
        """The current temperature α."""
        return self.log_alpha.exp()

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """One action for one observation, as float32 numpy in [-1, 1]."""
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
        a, _ = self.actor(o, deterministic)
        return a[0].cpu().numpy()

    def reset_critic(self) -> None:
        """Fresh critics and critic optimiser: PEBBLE does this after unsupervised pre-training."""
        new = EnsembleMLP(2, self.obs_dim + self.act_dim, 1, self.cfg.hidden_dim, self.cfg.hidden_depth)
        self.critic.load_state_dict(new.state_dict())
        self.critic_target.load_state_dict(new.state_dict())
        self.critic_opt = torch.optim.Adam(
            self.critic.parameters(), lr=self.cfg.lr, betas=self.cfg.betas, fused=True
        )

    def update(self, batch: Batch) -> dict[str, float]:
        """One SAC step (critic; actor and α on schedule; target EMA on schedule); returns metrics."""
        cfg = self.cfg
        obs, act, rew, next_obs, not_done = (
            torch.as_tensor(x, device=self.device) for x in batch
        )
        alpha = self.alpha.detach()

        with torch.no_grad():
            next_a, next_logp = self.actor(next_obs)
            target_q = self.critic_target(torch.cat([next_obs, next_a], -1)).min(0).values  # (B, 1)
            target = rew + not_done * cfg.gamma * (target_q - alpha * next_logp)
        q = self.critic(torch.cat([obs, act], -1))  # (2, B, 1)
        critic_loss = F.mse_loss(q, target.unsqueeze(0).expand_as(q), reduction="none").mean(1).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        metrics = {"critic_loss": critic_loss.item()}

        if self.updates % cfg.actor_update_every == 0:
            a, logp = self.actor(obs)
            # Critic weights detached: only dQ/da flows back into the actor, no critic gradients built.
            q_pi = self.critic(torch.cat([obs, a], -1), detach_params=True).min(0).values
            actor_loss = (alpha * logp - q_pi).mean()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            metrics["actor_loss"] = actor_loss.item()
            if cfg.learnable_temperature:
                alpha_loss = (self.alpha * (-logp.detach() - self.target_entropy)).mean()
                self.alpha_opt.zero_grad(set_to_none=True)
                alpha_loss.backward()
                self.alpha_opt.step()
            metrics["alpha"] = self.alpha.item()

        if self.updates % cfg.critic_target_update_every == 0:
            with torch.no_grad():
                torch._foreach_lerp_(
                    list(self.critic_target.parameters()), list(self.critic.parameters()), cfg.tau
                )
        self.updates += 1
        return metrics

    def state_dict(self) -> dict:
        """Networks, optimisers, α and the update counter, for checkpoints."""
        return {
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(), "log_alpha": self.log_alpha.detach().clone(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(), "updates": self.updates,
        }

    def load_state_dict(self, sd: dict) -> None:
        """Restore from ``state_dict()``."""
        # Optimisers keep loaded tensors (fused Adam's step counters) by reference: copy them, or two
        # agents restored from one live state dict would share and double-advance them.
        sd = copy.deepcopy(sd)
        self.actor.load_state_dict(sd["actor"])
        self.critic.load_state_dict(sd["critic"])
        self.critic_target.load_state_dict(sd["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(sd["log_alpha"])
        self.actor_opt.load_state_dict(sd["actor_opt"])
        self.critic_opt.load_state_dict(sd["critic_opt"])
        self.alpha_opt.load_state_dict(sd["alpha_opt"])
        self.updates = int(sd["updates"])
