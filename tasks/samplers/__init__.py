"""Episode samplers: the interface between an optimiser and a gymnasium environment.

:class:`EpisodeSampler` runs one episode per seed under given parameters. Its three
implementations return the same paths, bit for bit:

* :class:`InProcessSampler`: in this process, one episode after another;
* :class:`VectorEnvSampler`: gymnasium's ``AsyncVectorEnv``, sub-environments in subprocesses;
* :class:`RaySampler`: Ray actors, on this machine or a cluster (``pip install -e
  ".[distributed]"``).
"""

from tasks.samplers.base import EpisodeSampler
from tasks.samplers.in_process import InProcessSampler
from tasks.samplers.ray_actors import RaySampler
from tasks.samplers.vector_env import VectorEnvSampler

__all__ = ["EpisodeSampler", "InProcessSampler", "RaySampler", "VectorEnvSampler"]
