"""contactjax: contact-state segmentation and contact geometry from tool poses.

Public API: :func:`load_trial`, :func:`load_any` (NPZ, CSV, ROS bags), :func:`make_trial`,
:func:`save_trial`, :func:`analyze`, :class:`AnalysisConfig`, :class:`Result`, :class:`Trial`,
:func:`run_batch` (many trials), :class:`TaskHMM` / :func:`default_hmm` / :func:`load_hmm`
(the tunable HMM; training in ``contactjax.tune``), :func:`load_task` / :func:`analyze_task`
(task files and user-defined contact models); submodules ``contacts``, ``lm``, ``hmm``,
``estimate``, ``segment``, ``simulate``, ``metrics``, ``kinematics``, ``readers``.
"""

from . import _config  # noqa: F401  (enables float64 before any array is made)
from .io import Trial as Trial
from .io import TrialError as TrialError
from .io import load_trial as load_trial
from .io import make_trial as make_trial
from .io import save_trial as save_trial
from .results import Result as Result
from .segment import AnalysisConfig as AnalysisConfig
from .segment import AnalysisError as AnalysisError
from .segment import analyze as analyze

from .batch import run_batch as run_batch
from .generic import analyze_task as analyze_task
from .hmm_model import TaskHMM as TaskHMM
from .hmm_model import default_hmm as default_hmm
from .hmm_model import load_hmm as load_hmm
from .hmm_model import save_hmm as save_hmm
from .readers import load_any as load_any
from .taskfile import load_task as load_task

__version__ = "0.1.0"
