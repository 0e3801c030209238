"""The edge wing: what runs a policy and collects samples, with no training code.

Policy runtimes as plain data (:class:`SNN`, :class:`FPNN`, :class:`RSTDPNet`; an Akida model,
:class:`AkidaPolicy`, run by the engine when the ``akida`` extra is installed) and their
artifact formats (:mod:`rivc.runtime.formats`), the IF neuron rules, the SNN simulator, the
softmax sampler, episodes (:mod:`rivc.runtime.rollout`), the in-process collector and the
networked edge (:mod:`rivc.runtime.edge`, imported on demand). Nothing here imports the
learner wing (:mod:`rivc.learn`); CI checks that with import contracts.
"""

from rivc.runtime.akida_policy import AkidaPolicy
from rivc.runtime.formats import ArtifactError, load_artifact, load_policy_file
from rivc.runtime.fpnn import FPNN
from rivc.runtime.neuron import NEURONS, IFNeuron, get_neuron
from rivc.runtime.rstdp_net import RSTDPNet
from rivc.runtime.simulate import simulate
from rivc.runtime.snn import SNN, SNNLayer

__all__ = [
    "AkidaPolicy",
    "FPNN",
    "NEURONS",
    "SNN",
    "ArtifactError",
    "IFNeuron",
    "RSTDPNet",
    "SNNLayer",
    "get_neuron",
    "load_artifact",
    "load_policy_file",
    "simulate",
]
