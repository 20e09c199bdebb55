"""The pipeline's stages: one module per stage, each with a STAGE declaration and a pure run(tables, params).

SHARED declares, once, the values several stages use. A stage names the ones it reads in STAGE["shared"] and finds
them in its params under the same name; `--set shared.NAME=VALUE` changes them for every such stage, and
`acqlib dag` shows which stages use each.
"""
from stages.common import criteria
from stages.common.sim.settings import shared_declarations

SHARED = {
    "expected_hz": {"default": 50.0, "ranges": [1.0, None],
                    "doc": "nominal fork-pose rate (Hz); the released script's windows count samples at this rate"},
    "window_hz": {"default": 3.0, "ranges": [0.01, None],
                  "doc": "pose smoothing and distance-filter window: int(expected_hz / window_hz) samples (16 at "
                         "50 Hz, 0.33 s); ingest excludes a trial with fewer poses"},
    "continuity_threshold": {"default": 0.75, "ranges": [0.0, 1.0],
                             "doc": "a roll or yaw step above this share of 2 pi between samples is a wrap "
                                    "(the reference's), in the smoothing and the extraction report alike"},
    "k_min": {"default": 4, "ranges": [1, None],
              "doc": "smallest library: the elbow sweep starts there (and uses it when no elbow is found), and "
                     "coverage_by_k shrinks the library down to it"},
    "export_profile": {"default": "robot", "choices": ["robot", "paper"],
                       "doc": "the exported actions (library and templates): \"robot\" with the authors' robot "
                              "adjustments (robot_*), robot-ready; \"paper\" the medoids as computed"},
    "utensil": {"default": "fork", "choices": ["fork", "spoon"],
                "doc": "the utensil the exported actions name (and the simulator builds)"},
    "path_steps": {"default": 20, "ranges": [2, None],
                   "doc": "samples per phase of a drawn fork path (extraction and library reports)"},
    "sample_seed": {"default": 0, "doc": "seed of the trials a report draws as its sample"},
    "cv_folds": {"default": 5, "ranges": [2, None],
                 "doc": "folds of the stratified cross-validations of the visual contexts (the food classifier, "
                        "the separability figure; fewer for a rare food)"},
    "world_frame": {"default": "world", "doc": "the motion-capture world frame static transforms hang from"},
    "camera_frame": {"default": "camera_color_optical_frame", "doc": "the RGB-D camera's optical frame"},
    "mouth_frame": {"default": "MouthBody", "doc": "the participant's mouth (the end of a trial)"},
    "kmedoids_method": {"default": "alternate", "choices": ["alternate", "pam"],
                        "doc": "scikit-learn-extra KMedoids method, the same for the sweep and the chosen k"},
    "kmedoids_init": {"default": "heuristic", "choices": ["heuristic", "random", "k-medoids++", "build"],
                      "doc": "KMedoids initialisation"},
    "kmedoids_max_iter": {"default": 300, "ranges": [1, None], "doc": "KMedoids iterations"},
    "kmedoids_random_state": {"default": 0, "doc": "KMedoids seed (used by the random inits)"},
    # The simulator's settings (sim_*, with the food instances' seed sim_seed) and the authors' robot adjustments
    # (robot_*: the library's robot export and the simulator), declared in stages/common/sim/settings.py.
    **shared_declarations(),
    # the success criteria of the validation and the online experiment (stages/common/criteria.py)
    **criteria.DECLARATIONS,
}

# What the engine (pipeline/) takes from the domain, named as strings, so that pipeline/ imports nothing from stages/
# (an import-linter contract checks it). "module" or "module:attribute".
ENGINE_HOOKS = {
    # the "raw" source: discover(dir) -> trials on disk, input_files(dir) -> what they read, read(source, params)
    "raw": "stages.common.raw",
    # `--schema-csv`: a paper-format CSV -> the schema_points table
    "schema_csv": "stages.common.schema:from_paper_csv",
    # the manual exclusion list shipped with the paper's data (workspaces start from a copy)
    "manual_exclusions": "stages.reference:manual_exclusions_file",
    # the on-demand calibrate stage's input: a CSV of observed robot outcomes -> the checked table, and its default file
    "observed_outcomes": "stages.calibrate:observed_table",
    "observed_outcomes_file": "stages.common.sim:observed_outcomes_file",
    # `acqlib synth`
    "synthesize": "stages.common.synth:synthesize",
    # what a run's report pages were made from (the line each page opens with): (info, load, param) -> dict
    "run_context": "stages.common.report:run_context",
}
