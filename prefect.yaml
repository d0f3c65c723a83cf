# Deployments of the r2lpl flows. `make serve` (r2lpl/pipeline/serve.py) starts a local Prefect
# server, creates the process work pool `r2lpl`, runs `prefect deploy --all` here and starts a
# worker; then, with PREFECT_API_URL=http://127.0.0.1:4200/api:
#   prefect deployment run evaluate/tiny -p run=demo --watch
#   prefect deployment run evaluate/cpu -p run=demo -p 'overrides=["evaluate.shards=8"]'
# Every flow takes: run, store (default $R2LPL_STORE, set by make serve), config (a YAML/JSON
# file), preset (tiny | cpu | paper), overrides (["section.field=value", ...]), dask_address;
# evaluate and rocl/round also take round, rocl/loop takes rounds.
name: r2lpl
prefect-version: 3.9.4

# No build or push: the worker runs the flows from this checkout (R2LPL_REPO, set by serve.py
# when it deploys; `prefect deploy` resolves it then).
build: null
push: null
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $R2LPL_REPO }}"

definitions:
  work_pool: &pool
    name: r2lpl
    work_queue_name: default

deployments:
  - name: tiny
    entrypoint: r2lpl/pipeline/flows.py:scenarios
    description: The run's scenario set (tiny preset).
    parameters: {preset: tiny}
    work_pool: *pool
  - name: cpu
    entrypoint: r2lpl/pipeline/flows.py:scenarios
    description: The run's scenario set (cpu preset).
    parameters: {preset: cpu}
    work_pool: *pool

  - name: tiny
    entrypoint: r2lpl/pipeline/flows.py:evaluate
    description: Sharded closed-loop evaluation (tiny preset).
    parameters: {preset: tiny}
    work_pool: *pool
  - name: cpu
    entrypoint: r2lpl/pipeline/flows.py:evaluate
    description: Sharded closed-loop evaluation (cpu preset).
    parameters: {preset: cpu}
    work_pool: *pool

  - name: tiny
    entrypoint: r2lpl/pipeline/flows.py:pretrain
    description: Anchors, expert samples, imitation pretraining (tiny preset).
    parameters: {preset: tiny}
    work_pool: *pool
  - name: cpu
    entrypoint: r2lpl/pipeline/flows.py:pretrain
    description: Anchors, expert samples, imitation pretraining (cpu preset).
    parameters: {preset: cpu}
    work_pool: *pool

  # ROCL rounds (flow `rocl`): `round` runs one round r from round r-1's outputs in the catalog
  # (-p run=demo -p round=1); `loop` runs rounds 1..R (-p rounds=3; default rocl.rounds), reusing
  # complete rounds. `round`/`loop` use the cpu preset, `round-tiny`/`loop-tiny` the tiny one;
  # -p preset=demo or -p 'overrides=["rocl.variant=r2-sft"]' pick another budget or variant.
  - name: round
    entrypoint: r2lpl/pipeline/flows.py:rocl_round
    description: One ROCL round (rollout, mine, retrieve, train, memory update, evaluate), cpu preset.
    parameters: {preset: cpu}
    work_pool: *pool
  - name: round-tiny
    entrypoint: r2lpl/pipeline/flows.py:rocl_round
    description: One ROCL round, tiny preset.
    parameters: {preset: tiny}
    work_pool: *pool
  - name: loop
    entrypoint: r2lpl/pipeline/flows.py:rocl_loop
    description: ROCL rounds 1..R (complete rounds reused), cpu preset.
    parameters: {preset: cpu}
    work_pool: *pool
  - name: loop-tiny
    entrypoint: r2lpl/pipeline/flows.py:rocl_loop
    description: ROCL rounds 1..R, tiny preset.
    parameters: {preset: tiny}
    work_pool: *pool
