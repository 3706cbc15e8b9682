"""Stage: io. The dataset contract (``softshape-dataset/1``) in, the results (``softshape-results/1``) out, with
atomic writes; every refusal is an :class:`InputError` naming file, frame and key."""

from .._errors import InputError
from ._dataset import (
    DATASET_FORMAT,
    Dataset,
    View,
    demo_folder,
    load_dataset,
    load_rig,
    replaced_folder,
    save_dataset,
)
from ._results import (
    RESULTS_FORMAT,
    finite_list,
    results_document,
    tip_cells,
    write_json_atomically,
    write_results,
    write_results_csv,
)

__all__ = ["DATASET_FORMAT", "RESULTS_FORMAT", "Dataset", "InputError", "View", "demo_folder", "finite_list",
           "load_dataset",
           "load_rig", "replaced_folder", "results_document", "save_dataset", "tip_cells", "write_json_atomically",
           "write_results", "write_results_csv"]
