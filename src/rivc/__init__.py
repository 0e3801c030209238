"""rivc — Robust Iterative Value Conversion: deep RL of SNN policies for neurochip-driven robots.

Two wings joined by a thin seam (docs/method.md, README "Layout"):

- :mod:`rivc.runtime` and :mod:`rivc.envs` — the edge: policy runtimes as data (the SNN and its
  simulator, the FPNN, R-STDP's net), artifact formats, the sampler, episodes, the networked
  edge, the tasks. They import nothing of the learner.
- :mod:`rivc.learn` — the learner: quantization (docs/method.md §2), networks, CVI targets (§3),
  conversion (§4), the learners and Algorithm 1 (§5), configuration and presets (§6), the
  methods (§7), run directories, the network server.
- The seam, imported by both and importing neither: :mod:`rivc.protocol` (typed messages),
  :mod:`rivc.task` (the task's settings), :mod:`rivc.transitions`, :mod:`rivc.seeding`,
  :mod:`rivc.io`, :mod:`rivc.keys`, :mod:`rivc.options`.
"""

__version__ = "0.2.0"

from rivc import envs as _envs  # noqa: E402,F401  (registers the tasks with gymnasium)
