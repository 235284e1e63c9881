"""Monte Carlo sweep of the discount bound γ* over random heterogeneous formations.

For every draw ``d`` of :func:`rfjax.rotorcraft.sample_draws`, every follower ``f`` and
every discount factor γ of a grid, the sweep records the gain learned from data by
Algorithm 1 (one exploration trajectory per follower serves the whole grid), the oracle
gain of the discounted ARE, the closed-loop stability of A + B K_f for both, the exact
critical discount γ_c, the printed bound γ* (eq. 20), the steady-state bias, the gain
error, the iterations and the status; from the data alone, the certificate of each
learned gain (:mod:`rfjax.certificate`) and γ_c from data; with ``regulator``, each
follower's learned output regulator (:mod:`rfjax.regulator`) against the oracle.

Where each part lives: :mod:`.config` (what determines the results), :mod:`.step` (what
one draw computes), :mod:`.store` (the files on disk: manifest, chunks, resume and merge),
:mod:`.driver` (the run loop) and :mod:`.table` (results.csv and summary.json).
"""

from .config import DEFAULT_GAMMA_GRID as DEFAULT_GAMMA_GRID
from .config import DEFAULT_GAMMAS as DEFAULT_GAMMAS
from .config import LEARNER_EPISODES as LEARNER_EPISODES
from .config import Shape as Shape
from .config import SweepConfig as SweepConfig
from .config import log_spaced as log_spaced
from .driver import peak_rss_mb as peak_rss_mb
from .driver import run as run
from .step import BIAS_LEADER_STATE as BIAS_LEADER_STATE
from .step import REFINE_STEPS as REFINE_STEPS
from .step import DrawResults as DrawResults
from .step import evaluate_draw as evaluate_draw
from .step import regulator_key as regulator_key
from .step import step_function as step_function
from .step import sweep_keys as sweep_keys
from .store import CHUNKS as CHUNKS
from .store import MANIFEST as MANIFEST
from .store import MANIFEST_VERSION as MANIFEST_VERSION
from .store import RESULTS as RESULTS
from .store import SESSIONS as SESSIONS
from .store import SUMMARY as SUMMARY
from .store import Plan as Plan
from .store import SweepError as SweepError
from .store import draw_slice as draw_slice
from .store import load as load
from .store import prepare as prepare
from .store import record_session as record_session
from .table import GAMMA_CRITICAL_TOLERANCE as GAMMA_CRITICAL_TOLERANCE
from .table import RATIO_BINS as RATIO_BINS
from .table import REGULATOR_COLUMNS as REGULATOR_COLUMNS
from .table import VERDICT_BAND as VERDICT_BAND
from .table import finish as finish
from .table import rows as rows
from .table import summarise as summarise
from .table import write_csv as write_csv
