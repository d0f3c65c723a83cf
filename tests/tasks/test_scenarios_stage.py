"""The scenarios stage names its task run after the set it makes or reads (the store folder's name, cfg.set_name)."""
from r2lpl.tasks import scenarios as scenarios_lib
from r2lpl.tasks import scenarios_stage


def _run_name(cfg: scenarios_lib.ScenariosConfig) -> str:
    # Prefect fills the template with the task's parameters (str.format)
    return scenarios_stage.scenarios_task.task_run_name.format(root="store", run="r", cfg=cfg)


def test_task_run_is_named_after_a_read_folder_not_the_default_split():
    cfg = scenarios_lib.ScenariosConfig(path="sets/synth-hard")
    assert cfg.split == "synth-random"  # the field's default, not what the run reads
    assert _run_name(cfg) == "scenarios-synth-hard"


def test_task_run_is_named_after_a_generated_split_and_its_seed():
    assert _run_name(scenarios_lib.ScenariosConfig(split="synth-hard", seed=3)) == "scenarios-synth-hard-s3"
    assert _run_name(scenarios_lib.ScenariosConfig(split="synth-val")) == "scenarios-synth-val"
