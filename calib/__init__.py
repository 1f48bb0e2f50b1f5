"""calib: sensor-model parameters fitted to logged runs with optimistix.

The public API is re-exported here name by name; the modules behind it are private:

* ``_beam_mixture``: the ultrasound range model of Probabilistic Robotics 6.3 (hit Gaussian
  around the ray-cast expected range inside the cone, short exponential, max spike, uniform
  floor, range scale and bias, opening angle), maximum likelihood by BFGS, all sensors at once;
* ``_inverse``: inverse-model parameters by Levenberg-Marquardt against empirical occupancy
  frequencies of the cells around each beam (Forouher et al.'s Fig. 3);
* ``_underwater``: absorption (dB/m) and reflection coefficients from echo intensity against
  range (Levenberg-Marquardt in the log domain);
* ``underwater_logs``: the same from a user's recordings (Humminbird ``.SON`` pings, jaxfusion
  logs with echo profiles): the bottom echo and its surface multiple per ping, source level,
  spreading, absorption and bottom reflection with standard errors, and what the data identify;
* ``_result``: :class:`FitResult` (parameters, standard errors, result code, steps);
* ``_params_io``: the JSON file the mapping pipeline reads;
* ``_scenes``: seeded simulated calibration runs with known truth;
* ``_pioneer``: the real 8-sonar Pioneer log and its reference map;
* ``_from_logs``: calibration from the user's own logs against a reference map (or the logs'
  own camera layer), with held-out validation (``jaxfusion calibrate ultrasound LOG...``);
* ``_pipelines``: the calibration pipelines (fit on a seeded run, print the fit, check that the
  calibrated model maps no worse than the default) and the calibration JSON they write.

Fits never raise for a solver failure (``throw=False``): the result code says so.
"""

from ._beam_mixture import (
    PARAM_NAMES,
    TABLE_STEP_DEG,
    BeamMixture,
    RangeData,
    RayTable,
    Segments,
    beam_mixture,
    expected_range,
    expected_range_table,
    fit_range_model,
    log_likelihood,
    pack,
    range_data,
    range_data_from_simlog,
    ray_table,
    ray_table_of,
    segment_neighbours,
    segments_from_occupancy,
    segments_from_world,
    unpack,
)
from ._from_logs import (
    HOLDOUT,
    INVERSE_MODELS,
    CalibrationInputError,
    LogCalibration,
    LogReadings,
    Reference,
    SensorFit,
    calibrate_logs,
    camera_reference,
    check_frames,
    read_log_readings,
    read_reference,
)
from ._inverse import (
    ANGLE_BOUND,
    FREE_SCALE_BOUND,
    PIN_FRACTION,
    InverseFit,
    OccupancyTable,
    fit_inverse_model,
    fit_inverse_models,
    occupancy_table,
    occupancy_tables,
    predicted,
    target,
)
from ._params_io import (
    FORMAT,
    MODEL_TYPES,
    VERSION,
    beam_fov,
    fusion_kwargs,
    load_params,
    model_from_params,
    model_to_params,
    save_params,
    sensor_models,
    validate_params,
)
from ._pioneer import (
    BEAM_WIDTH_RAD,
    BEARINGS_DEG,
    SONAR_IDS,
    PioneerLog,
    ReferenceMap,
    class_agreement,
    occupied_iou,
    pioneer_grid,
    read_pioneer,
    reference_map,
    udacity_reference_map,
    write_pioneer_log,
)
from ._pipelines import (
    CLAIM_KIND,
    DETECTION_TOLERANCE,
    WIDTH_TOLERANCE_M,
    calibrate_inverse,
    calibrate_srf08,
    calibrate_underwater,
    check_seeds,
    forward_model_from_fit,
    glass_pane,
    glass_pane_forward,
    no_worse,
    office_holdout,
    pioneer,
    run_calibration,
)
from ._result import FitResult, result_message, result_name
from ._scenes import (
    SRF08_RING,
    EchoLog,
    calibration_route,
    calibration_world,
    echo_intensity_log,
    office_calibration_log,
    office_grid,
    office_holdout_route,
    office_route,
    office_world,
    srf08_calibration_log,
)
from ._underwater import PAPER_ABSORPTION, fit_absorption, nearest_materials
from .underwater_logs import (
    DB_PER_COUNT,
    BottomEchoes,
    EchoFit,
    MissingAmplitudeError,
    calibrate_underwater_recordings,
    detect_bottom_echoes,
    fit_bottom_echoes,
    francois_garrison_db_per_m,
    read_bottom_echoes,
    simulate_echo_profiles,
    underwater_failures,
    underwater_params_doc,
    underwater_report,
)

__all__ = ["PARAM_NAMES", "BeamMixture", "RangeData", "Segments", "beam_mixture", "expected_range",
           "fit_range_model", "log_likelihood", "pack", "range_data", "range_data_from_simlog",
           "segments_from_occupancy", "segments_from_world", "unpack", "ANGLE_BOUND", "FREE_SCALE_BOUND",
           "PIN_FRACTION", "InverseFit", "OccupancyTable",
           "fit_inverse_model", "fit_inverse_models", "occupancy_table", "occupancy_tables", "predicted", "target",
           "FORMAT", "MODEL_TYPES", "VERSION",
           "beam_fov", "sensor_models", "fusion_kwargs", "load_params", "model_from_params", "model_to_params", "save_params",
           "validate_params", "BEAM_WIDTH_RAD", "BEARINGS_DEG", "PioneerLog", "ReferenceMap", "occupied_iou",
           "pioneer_grid", "read_pioneer", "reference_map", "udacity_reference_map", "class_agreement", "FitResult", "result_message", "result_name",
           "SRF08_RING", "EchoLog", "calibration_route", "calibration_world", "echo_intensity_log",
           "srf08_calibration_log", "office_world", "office_route", "office_holdout_route", "office_calibration_log",
           "office_grid", "PAPER_ABSORPTION", "fit_absorption", "nearest_materials",
           "CLAIM_KIND", "DETECTION_TOLERANCE", "WIDTH_TOLERANCE_M", "calibrate_inverse", "calibrate_srf08",
           "calibrate_underwater", "glass_pane", "forward_model_from_fit", "glass_pane_forward",
           "no_worse", "office_holdout", "pioneer", "run_calibration",
           "DB_PER_COUNT", "BottomEchoes", "EchoFit", "MissingAmplitudeError", "calibrate_underwater_recordings",
           "detect_bottom_echoes", "fit_bottom_echoes", "francois_garrison_db_per_m", "read_bottom_echoes",
           "simulate_echo_profiles", "underwater_failures", "underwater_params_doc", "underwater_report",
           "HOLDOUT", "INVERSE_MODELS", "CalibrationInputError", "LogCalibration", "LogReadings", "Reference",
           "SensorFit", "calibrate_logs", "camera_reference", "check_frames", "read_log_readings", "read_reference",
           "SONAR_IDS", "write_pioneer_log", "TABLE_STEP_DEG", "RayTable", "expected_range_table", "ray_table",
           "segment_neighbours", "ray_table_of", "check_seeds"]
