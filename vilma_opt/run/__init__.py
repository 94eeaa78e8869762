"""The commands as library calls: each reads its inputs, runs the stages and writes one folder.

``vilma-opt refine`` is :func:`refine_file`, ``estimate`` :func:`estimate_file`, ``reconstruct``
:func:`reconstruct_file`, ``compare`` :func:`compare_cloud_files` / :func:`compare_theta_files` /
:func:`compare_trajectory_files`, ``simulate`` :func:`simulate_folder`, ``demo`` :func:`demo`,
``batch`` :func:`vilma_opt.run.batch.run_batch`. Every folder is staged and published only
when complete (:class:`vilma_opt.io.atomic.StagedOutputDir`), with the resolved config beside
the outputs. The stages below never write folders; the CLI above only parses and prints.
"""

from .cloud import CHUNK_PROFILES, stream_cloud
from .compare import compare_cloud_files, compare_theta_files, compare_trajectory_files
from .estimate import estimate_file
from .reconstruct import reconstruct_file
from .refine import RefineRun, refine_file, refine_to_folder, run_refine
from .scan import CaptureScan, scan_capture
from .simulate import demo, simulate_folder
from .theta import ThetaRun, refine_source

__all__ = [
    "CHUNK_PROFILES",
    "CaptureScan",
    "RefineRun",
    "ThetaRun",
    "compare_cloud_files",
    "compare_theta_files",
    "compare_trajectory_files",
    "demo",
    "estimate_file",
    "reconstruct_file",
    "refine_file",
    "refine_source",
    "refine_to_folder",
    "run_refine",
    "scan_capture",
    "simulate_folder",
    "stream_cloud",
]
