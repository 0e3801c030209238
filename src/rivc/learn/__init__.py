"""The learner wing: quantization, networks, CVI targets, conversion, the learners, Algorithm 1,
configuration and presets, run directories and the network server (docs/method.md).

It may import the edge wing (:mod:`rivc.runtime`, to build the policies it sends); the edge
wing never imports it (import contracts in ``pyproject.toml``, checked in CI).
"""
