"""A plain NumPy implementation of skill length relabeling, loop by loop as the paper
writes it (Algorithm 2 with the equation's count, see relabel.py): the reference that the
jitted `relabel` is tested against and benchmarked against.

It reads the Flax parameter tree directly and re-implements the few layers it needs
(Dense, ELU/ReLU, the LSTM cell), so it shares no code with the JAX model.
"""
from __future__ import annotations

import numpy as np


def _dense(p, x):
    return x @ np.asarray(p["kernel"], np.float64) + (np.asarray(p["bias"], np.float64)
                                                      if "bias" in p else 0.0)


def _mlp(p, x, activation):
    act = {"elu": lambda v: np.where(v > 0, v, np.expm1(np.minimum(v, 0))),
           "relu": lambda v: np.maximum(v, 0)}[activation]
    n = len(p)
    for i in range(n):
        x = _dense(p[f"dense_{i}"], x)
        if i < n - 1:
            x = act(x)
    return x


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def _lstm_last_hidden(p, seq, hidden):
    h = np.zeros(hidden)
    c = np.zeros(hidden)
    for x in seq:
        gate = lambda g: _dense(p[f"i{g}"], x) + _dense(p[f"h{g}"], h)
        i, f, g, o = _sigmoid(gate("i")), _sigmoid(gate("f")), np.tanh(gate("g")), _sigmoid(gate("o"))
        c = f * c + i * g
        h = o * np.tanh(c)
    return h


class NumpyModel:
    """The three functions relabeling needs: q's mean skill, phi, psi."""

    def __init__(self, params, cfg):
        self.p = params["params"]
        self.cfg = cfg

    def skill(self, key_states):
        c = self.cfg
        if c.model.skill_encoder == "lstm":
            features = _lstm_last_hidden(self.p["key_state_lstm"]["cell"], key_states, c.model.hidden)
        else:
            features = np.reshape(key_states, -1)
        out = _mlp(self.p["skill_encoder_head"]["mlp"], features, "elu")
        return np.tanh(out[: c.model.skill_dim])

    def phi(self, s, z):
        return _mlp(self.p["skill_state_rep_mlp"], np.concatenate([s, z]), "relu")

    def psi(self, s):
        return _mlp(self.p["state_rep_mlp"], s, "relu")

    def similarity(self, s, z, s_next):
        """The NCE logit: <phi, psi> / tau, with unit phi, psi for cfg.loss.similarity="cosine"."""
        phi, psi = self.phi(s, z), self.psi(s_next)
        if self.cfg.loss.similarity == "cosine":
            phi, psi = phi / np.linalg.norm(phi), psi / np.linalg.norm(psi)
        return float(phi @ psi) / self.cfg.loss.nce_temperature


def episode_bounds(timeouts):
    """[(first, last)] index pairs of episodes (a timeout marks an episode's last step)."""
    ends = list(np.flatnonzero(np.asarray(timeouts, bool)))
    if not ends or ends[-1] != len(timeouts) - 1:
        ends.append(len(timeouts) - 1)
    starts = [0] + [e + 1 for e in ends[:-1]]
    return list(zip(starts, ends))


def relabel_reference(params, observations, timeouts, lengths, cfg, starts=None):
    """New lengths for `starts` (default all), one start and one alpha at a time.

    For each start t in an episode ending at e (t + H' <= e must hold, i.e. H' <= e - t):
      z_t = tanh(mean q(s_t, s_{t+a}, s_{t+b}, s_{t+H_t-1})), key offsets evenly spaced;
      for alpha = 1 .. : stop at the first alpha with alpha > e - t, alpha >= delta_max or
      f(s_t, z_t, s_{t+alpha}) <= eps;  H' = 1 + (alphas that passed);
      H' = clip(H', delta_min, delta_max), then min(H', e - t).
    Starts with e - t < delta_min get delta_min (they cannot hold a skill).
    """
    model = NumpyModel(params, cfg)
    obs = np.asarray(observations, np.float64)
    lengths = np.asarray(lengths)
    out = np.array(lengths, np.int32, copy=True)
    episode_of = {}
    for first, last in episode_bounds(timeouts):
        for t in range(first, last + 1):
            episode_of[t] = last
    for t in (range(len(obs)) if starts is None else starts):
        left = episode_of[t] - t
        if left < cfg.relabel.delta_min:
            out[t] = cfg.relabel.delta_min
            continue
        h = min(int(lengths[t]), left + 1)
        k = cfg.model.num_key_states
        offsets = [int(np.round(i * (h - 1) / (k - 1))) for i in range(k)]
        z = model.skill(obs[[t + o for o in offsets]])
        passed = 0
        for alpha in range(1, cfg.relabel.delta_max):
            if alpha > left or model.similarity(obs[t], z, obs[t + alpha]) <= cfg.relabel.eps:
                break
            passed += 1
        out[t] = min(max(1 + passed, cfg.relabel.delta_min), cfg.relabel.delta_max, left)
    return out
