"""contactjax: contact-state segmentation and contact geometry from tool poses.

Public API: :func:`load_trial`, :func:`make_trial`, :func:`save_trial`, :func:`analyze`,
:class:`AnalysisConfig`, :class:`Result`, :class:`Trial`; submodules ``contacts``,
``lm``, ``hmm``, ``estimate``, ``segment``, ``simulate``, ``metrics``.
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

__version__ = "0.1.0"
