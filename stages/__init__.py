"""The pipeline's stages: one module per stage, each with a STAGE declaration and a pure run(tables, params).

SHARED declares, once, the values several stages use. A stage names the ones it reads in STAGE["shared"] and finds
them in its params under the same name; `--set shared.NAME=VALUE` changes them for every such stage, and
`acqlib dag` shows which stages use each.
"""
from stages.common.sim.settings import shared_declarations

SHARED = {
    "expected_hz": {"default": 50.0, "ranges": [1.0, None],
                    "doc": "nominal fork-pose rate (Hz); the released script's windows count samples at this rate"},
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
