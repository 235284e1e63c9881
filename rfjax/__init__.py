"""rfjax: model-free heterogeneous formation control of rotorcraft, batched in JAX.

Liu, Peng, Modares, Kiumarsi and Lewis, "Heterogeneous formation control of multiple
rotorcrafts with unknown dynamics using reinforcement learning": each follower learns its
discounted optimal tracking gain by off-policy policy iteration on its own data.

rfjax computes in float64: enable it before use with
``jax.config.update("jax_enable_x64", True)``. On CPU, call ``rfjax.configure_host()``
before the first computation too (one BLAS thread, a larger XLA pool, XLA's elemental fusion
emitter: see ``rfjax._host``; ``configure_threads`` is its former name).
"""

from importlib.metadata import PackageNotFoundError, version

from . import certificate as certificate
from . import channels as channels
from . import data as data
from . import flight as flight
from . import formation as formation
from . import learner as learner
from . import oracle as oracle
from . import output_regulation as output_regulation
from . import regulator as regulator
from . import rollout as rollout
from . import rotorcraft as rotorcraft
from . import tracking as tracking
from ._host import configure_host as configure_host
from ._host import configure_threads as configure_threads
from .certificate import Certificate as Certificate
from .certificate import Verdict as Verdict
from .certificate import certify as certify
from .certificate import gamma_critical_from_data as gamma_critical_from_data
from .data import BellmanData as BellmanData
from .data import DataSettings as DataSettings
from .data import MeasurementNoise as MeasurementNoise
from .data import Sinusoids as Sinusoids
from .data import rediscount as rediscount
from .formation import Graph as Graph
from .formation import make_graph as make_graph
from .learner import LearningError as LearningError
from .learner import LearnResult as LearnResult
from .learner import LearnStats as LearnStats
from .learner import Status as Status
from .learner import learn as learn
from .learner import status_name as status_name
from .lqr import learn_lqr as learn_lqr
from .oracle import CareStatus as CareStatus
from .oracle import critical_discount as critical_discount
from .oracle import discount_bound as discount_bound
from .oracle import discounted_lqr as discounted_lqr
from .oracle import discounted_lqr_checked as discounted_lqr_checked
from .oracle import tracking_lqr as tracking_lqr
from .oracle import tracking_system as tracking_system
from .output_regulation import learn_output_regulator as learn_output_regulator
from .regulator import RegulatorResult as RegulatorResult
from .regulator import RegulatorStats as RegulatorStats
from .regulator import learn_regulator as learn_regulator
from .rollout import collect as collect
from .tracking import learn_tracking as learn_tracking

try:
    __version__ = version("rfjax")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"
