# ruff: noqa: I001  (imports in pipeline order on purpose: this file is the table of contents)
"""fdi: data-driven fault detection and isolation on top of any input/output dataset.

Read in pipeline order: scaling -> regressors -> RBF network (K-means centres,
p-nearest widths) -> trainers (RLS scan, gradients through the free-run rollout)
-> dependent / independent models -> residuals and filters -> thresholds and
detection -> classifier and isolation -> metrics.
"""

# --- models (scaling, RBF, K-means, RLS, regressors, dependent/independent, training, save/load)
from ._models._scaling import MinMaxScaler as MinMaxScaler
from ._models._scaling import fit_scaler as fit_scaler
from ._models._regressors import DEFAULT_INPUT_COLUMNS as DEFAULT_INPUT_COLUMNS
from ._models._regressors import DEFAULT_OUTPUT_COLUMNS as DEFAULT_OUTPUT_COLUMNS
from ._models._regressors import RegressorSpec as RegressorSpec
from ._models._regressors import build_regressors as build_regressors
from ._models._regressors import stack_columns as stack_columns
from ._models._rbf import RBFNetwork as RBFNetwork
from ._models._rbf import rbf_from_centres as rbf_from_centres
from ._models._kmeans import KMeansResult as KMeansResult
from ._models._kmeans import kmeans as kmeans
from ._models._kmeans import p_nearest_widths as p_nearest_widths
from ._models._rls import RLSState as RLSState
from ._models._rls import SqrtRLSState as SqrtRLSState
from ._models._rls import rls_init as rls_init
from ._models._rls import rls_update as rls_update
from ._models._rls import fit_rls as fit_rls
from ._models._narx import NARXModel as NARXModel
from ._models._narx import NARX_PRESETS as NARX_PRESETS
from ._models._narx import init_narx as init_narx
from ._models._narx import fit_narx_rls as fit_narx_rls
from ._models._narx import predict_dependent as predict_dependent
from ._models._narx import predict_independent as predict_independent
from ._models._train_grad import simulation_loss as simulation_loss
from ._models._train_grad import train_narx_grad as train_narx_grad
from ._models._fit_free_run import fit_free_run as fit_free_run
from ._models._sidecar import SavedFileNotFoundError as SavedFileNotFoundError
from ._models._sidecar import SavedFormatError as SavedFormatError
from ._models._serialise import save_model as save_model
from ._models._serialise import load_model as load_model

# --- detection (residuals, filters, thresholds, isolation decision, metrics)
from ._labels import FAULT_CLASSES as FAULT_CLASSES
from ._labels import N_CLASSES as N_CLASSES
from ._labels import fault_index as fault_index
from ._labels import fault_name as fault_name
from ._labels import labels_from_names as labels_from_names
from ._labels import names_from_labels as names_from_labels
from ._detection._residuals import residual as residual
from ._detection._residuals import low_pass_filter as low_pass_filter
from ._detection._residuals import residual_norm as residual_norm
from ._detection._residuals import Residuals as Residuals
from ._detection._residuals import compute_residuals as compute_residuals
from ._detection._thresholds import Thresholds as Thresholds
from ._detection._thresholds import paper_thresholds as paper_thresholds
from ._detection._thresholds import thresholds_from_fault_free as thresholds_from_fault_free
from ._detection._thresholds import Detection as Detection
from ._detection._thresholds import detect as detect
from ._detection._thresholds import band_exceedance as band_exceedance
from ._detection._thresholds import consecutive_score as consecutive_score
from ._detection._conformal import BandCalibration as BandCalibration
from ._detection._conformal import conformal_bands as conformal_bands
from ._detection._conformal import min_calibration_runs as min_calibration_runs
from ._detection._conformal import scale_thresholds as scale_thresholds
from ._detection._conformal import widen_to_run_maxima as widen_to_run_maxima
from ._detection._cusum import Cusum as Cusum
from ._detection._cusum import cusum as cusum
from ._detection._isolation import PAPER_ISOLATION_THRESHOLD as PAPER_ISOLATION_THRESHOLD
from ._detection._isolation import Isolation as Isolation
from ._detection._isolation import isolate as isolate
from ._detection._isolation import decision_from_filtered as decision_from_filtered
from ._detection._rejection import UNKNOWN as UNKNOWN
from ._detection._rejection import class_fit as class_fit
from ._detection._rejection import rejection_threshold as rejection_threshold
from ._detection._rejection import reject_unknown as reject_unknown
from ._scoring._masks import grace_mask as grace_mask
from ._scoring._masks import scored_mask as scored_mask
from ._scoring._metrics import DetectionCounts as DetectionCounts
from ._scoring._metrics import detection_counts as detection_counts
from ._scoring._metrics import detection_rates as detection_rates
from ._scoring._metrics import per_class_tdr as per_class_tdr
from ._scoring._events import Events as Events
from ._scoring._events import find_events as find_events
from ._scoring._events import EventMetrics as EventMetrics
from ._scoring._events import event_metrics as event_metrics
from ._scoring._metrics import confusion_counts as confusion_counts
from ._scoring._metrics import normalise_confusion as normalise_confusion
from ._scoring._metrics import confusion_matrix as confusion_matrix
from ._scoring._metrics import isolation_counts as isolation_counts
from ._scoring._metrics import isolation_accuracy as isolation_accuracy
from ._scoring._metrics import ScenarioMetrics as ScenarioMetrics
from ._scoring._metrics import scenario_metrics as scenario_metrics
from ._scoring._roc import RocCounts as RocCounts
from ._scoring._roc import roc_counts as roc_counts
from ._scoring._roc import roc_from_counts as roc_from_counts
from ._scoring._roc import roc_curve as roc_curve
from ._scoring._roc import roc_auc as roc_auc
from ._scoring._roc import tdr_at_far as tdr_at_far
from ._scoring._roc import minimum_detectable_fault as minimum_detectable_fault
from ._scoring._summary import summarise_scenario as summarise_scenario
from ._scoring._robustness import fault_free_far as fault_free_far
from ._scoring._robustness import robustness_block as robustness_block
from ._scoring._robustness import pooled_isolation as pooled_isolation
from ._scoring._out_of_range import score_out_of_range as score_out_of_range
from ._scoring._groups import score_group as score_group
from ._scoring._groups import score_ramps as score_ramps
from ._diagnosis._adapt import Adaptation as Adaptation
from ._diagnosis._adapt import AdaptState as AdaptState
from ._diagnosis._adapt import AdaptiveDiagnosis as AdaptiveDiagnosis
from ._diagnosis._adapt import adapt_scan as adapt_scan
from ._diagnosis._adapt import free_run_features as free_run_features
from ._diagnosis._adapt import diagnose_adaptive as diagnose_adaptive
from ._diagnosis._adapt import FEATURES as ADAPTATION_FEATURES  # noqa: F401
from ._diagnosis._log_checks import LOG_COLUMNS as LOG_COLUMNS
from ._diagnosis._log_checks import LogError as LogError
from ._diagnosis._log_checks import check_log as check_log
from ._diagnosis._log import LogDiagnosis as LogDiagnosis
from ._diagnosis._log import LogEvent as LogEvent
from ._diagnosis._log import diagnose_log as diagnose_log
from ._diagnosis._log import estimate_events as estimate_events
from ._diagnosis._log import log_events as log_events
from ._diagnosis._log import log_false_alarm as log_false_alarm

# --- the classifier and the whole detector (paper Fig. 18)
from ._models._classifier import FaultClassifier as FaultClassifier
from ._models._classifier import classify as classify
from ._models._classifier import fit_classifier as fit_classifier
from ._models._classifier import classification_accuracy as classification_accuracy
from ._models._classifier import select_hidden as select_hidden
from ._detection._detector import Detector as Detector
from ._detection._detector import Diagnosis as Diagnosis
from ._detection._detector import diagnose as diagnose
from ._detection._detector_io import DetectorFormatError as DetectorFormatError
from ._detection._detector_io import DetectorNotFoundError as DetectorNotFoundError
from ._detection._detector_io import load_detector as load_detector
from ._detection._detector_io import save_detector as save_detector
from ._detection._detector_io import read_detector_meta as read_detector_meta
from ._diagnosis._sensitivity import TrajectorySignature as TrajectorySignature
from ._diagnosis._sensitivity import signature_matrix_steady as signature_matrix_steady
from ._diagnosis._sensitivity import signature_matrix_trajectory as signature_matrix_trajectory
from ._diagnosis._sensitivity import steady_outputs as steady_outputs
from ._diagnosis._estimate import FaultEstimate as FaultEstimate
from ._diagnosis._estimate import estimate_fault as estimate_fault
from ._diagnosis._estimate import replay_carries as replay_carries
from ._diagnosis._design import DesignSet as DesignSet
from ._diagnosis._design import BandDesign as BandDesign
from ._diagnosis._design import CusumDesign as CusumDesign
from ._diagnosis._design import design_set as design_set
from ._diagnosis._design import evaluate_design as evaluate_design
from ._diagnosis._design import calibrate_bands as calibrate_bands
from ._diagnosis._design import design_roc as design_roc
from ._diagnosis._design import design_gradient as design_gradient
from ._diagnosis._design import design_cusum as design_cusum
from ._scenarios import TABLE4_ONSETS as TABLE4_ONSETS
from ._scenarios import ScenarioBatch as ScenarioBatch
from ._scenarios import inputs_of as inputs_of
from ._scenarios import make_batch as make_batch
from ._scenarios import run_scenarios as run_scenarios
from ._scenarios import run_scenarios_batched as run_scenarios_batched
from ._scenarios import single_fault as single_fault
from ._scenarios import stack_faults as stack_faults
from ._scenarios import TABLE4_WINDOW as TABLE4_WINDOW
from ._scenarios import table4_faults as table4_faults
from ._seeds import seed_roles as seed_roles
from ._seeds import role_seeds as role_seeds
from ._seeds import seed_owner as seed_owner

# --- training a whole detector (the one `mvem-fdi reproduce`, `train` and sweeps use)
from ._training._config import PAPER_TABLE5 as PAPER_TABLE5
from ._training._config import TRAIN_FACTORS as TRAIN_FACTORS
from ._training._config import UNSEEN as UNSEEN
from ._training._config import UNSEEN_SHIFT as UNSEEN_SHIFT
from ._training._config import TRAIN_STAGES as TRAIN_STAGES
from ._training._config import TrainConfig as TrainConfig
from ._training._config import StageLog as StageLog
from ._training._config import data_roles as data_roles
from ._training._plans import scenario_plans as scenario_plans
from ._training._plans import OUT_OF_RANGE as OUT_OF_RANGE
from ._training._plans import out_of_range_faults as out_of_range_faults
from ._training._model import free_run_mae as free_run_mae
from ._training._train import TrainedDetector as TrainedDetector
from ._training._train import train_detector as train_detector

# one distribution (mvem-fdi) ships both packages: one version, read once by mvem_jax
from mvem_jax import __version__ as __version__  # noqa: E402

# the public sweep subpackage
from . import sweep as sweep  # noqa: E402
