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

# The inputs no stage makes, declared once: the engine builds the run's catalog, RunConfig's keywords, the CLI flags
# and `acqlib init` from this table (pipeline/sources.py; its docstring lists the keys). A location is a path
# template ({data}: the artifact root, {workspace}: the workspace); "shipped" names the file used where the template
# cannot apply (no workspace) or there is no template. With "stands_for", the source is an import: given, it replaces
# that stage output (and the stages that make it); not given, it is not part of the run.
SOURCES = {
    "raw": {"kind": "directory", "reader": "stages.common.raw", "location": "{data}/raw", "init": "mkdir",
            "when_empty": "stages.common.synth:default_dataset",
            "flag": "--raw", "metavar": "DIR", "help": "raw recordings directory (default: <data>/raw)"},
    "manual_exclusions": {
        "kind": "csv", "columns": ["participant", "food", "trial", "reason"], "what": "manual exclusion list",
        "location": "{workspace}/manifests/manual_exclusions.csv", "init": "copy",
        "shipped": "stages.reference:manual_exclusions_file",   # the paper's list, shipped with its data
        "missing": "restore it (`acqlib init DIR` writes the paper's) or pass --manual-exclusions FILE",
        "flag": "--manual-exclusions", "metavar": "FILE",
        "help": "CSV of manual exclusions (default: <workspace>/manifests/manual_exclusions.csv)"},
    "instance_masks": {   # label images subject{N}_{food}/{trial}.png, keyed by trial_id; none by default
        "kind": "files", "pattern": "*.png", "key": "trial_id", "column": "png",
        "flag": "--masks", "metavar": "DIR", "help": "external instance masks: subject{N}_{food}/{trial}.png label images"},
    "observed_outcomes": {   # the on-demand calibrate stage's input
        "kind": "import", "convert": "stages.calibrate:observed_table", "comment": "#", "what": "observed outcomes",
        "shipped": "stages.common.sim:observed_outcomes_file",
        "flag": "--observed", "metavar": "FILE",
        "help": "observed robot outcomes for the on-demand calibrate stage (default: the paper's baselines)"},
    "schema_csv": {   # the regression entry point: the paper's published schema points instead of the extraction
        "kind": "import", "stands_for": "schema_points", "convert": "stages.common.schema:from_paper_csv",
        "flag": "--schema-csv", "metavar": "FILE",
        "help": "take schema points from a CSV in the paper's format instead of extracting them"},
}

# The key most exclusion rows name (a stage that fans out over another key, or declares "exclusion_key", names that
# one): its rows are the excluded trials, and the exclusion tables carry it as a column of its own.
EXCLUSION_KEY = "trial_id"

# The libraries whose versions decide the numbers in the artifacts (every run manifest records them).
LIBRARIES = ("numpy", "scipy", "pandas", "pyarrow", "opencv-python-headless", "pillow", "scikit-learn",
             "scikit-learn-extra", "kneed", "pybullet", "dask", "distributed", "mcap", "mcap-ros2-support")

# Commands the stage package adds to the CLI: {name: {"help", "arguments": [(flags, argparse keywords)], "run":
# "module:function"}}; run(args, progress) -> exit code, progress(label, total) -> a progress line with step/close.
COMMANDS = {
    "synth": {
        "help": "write a synthetic dataset in the published layout (or as MCAP)",
        "arguments": [
            (["dir"], {"metavar": "DIR", "help": "where to write the recordings (created if missing)"}),
            (["--size"], {"choices": ["default", "small", "paper"], "default": "default",
                          "help": "default: 60 trials (6 participants x 5 foods x 2); small: its first 30 "
                                  "(3 participants); paper: 524 trials like the study"}),
            (["--seed"], {"type": int, "default": 0,
                          "help": "random seed; the same seed gives byte-identical files"}),
            (["--format"], {"choices": ["csv", "mcap"], "default": "csv",
                            "help": "csv: the published CSV/PNG/JPG layout; mcap: one ROS 2 MCAP file per trial"}),
            (["--scene"], {"choices": ["realistic", "clean"], "default": "realistic",
                           "help": "realistic (default): first frames with depth holes, a hand, the marker fork, "
                                   "tape, a mat, touching pieces, poses at ~110 Hz; clean: the plain plate scene at "
                                   "~50 Hz"}),
        ],
        "run": "stages.common.synth:command",
    },
}

# What else the engine (pipeline/) takes from the domain, named as strings, so that pipeline/ imports nothing from
# stages/ (an import-linter contract checks it). "module" or "module:attribute".
ENGINE_HOOKS = {
    # what a run's report pages were made from (the line each page opens with): (info, load, param) -> dict
    "run_context": "stages.common.report:run_context",
    # the run's exclusion summary: (rows of every stage, load) -> {"line", ...} or None (stages.common.exclusions)
    "exclusion_summary": "stages.common.exclusions:summary",
}
