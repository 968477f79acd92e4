"""Evaluation: flow metrics (AEPE, Fl, outlier rates, speed bins), OpenCV baselines, submission writers."""
from coteach.eval.baselines import BASELINES, baseline, dis_flow, farneback_flow, zero_flow
from coteach.eval.metrics import (MetricAccumulator, aepe, endpoint_error, evaluate, fl_all,
                                  flow_metrics, known_gt)
from coteach.eval.submission import (kitti_path, missing_files, sintel_path, submission_path,
                                     write_kitti, write_sintel, write_submission)

__all__ = ["BASELINES", "MetricAccumulator", "aepe", "baseline", "dis_flow", "endpoint_error",
           "evaluate", "farneback_flow", "fl_all", "flow_metrics", "kitti_path", "known_gt",
           "missing_files", "sintel_path", "submission_path", "write_kitti", "write_sintel",
           "write_submission", "zero_flow"]
