# The project's scheduled deployments for a work pool of type `process`:
#
#   make server                 # terminal 1: the local Prefect server and its dashboard
#   make deploy                 # creates the pool `parallelcbf-process`, runs `prefect deploy --all`
#   make worker                 # terminal 2: a process worker that runs the scheduled flow runs
#
# The same deployments as deployments/serve.py (`make serve`), which needs no pool or worker:
# two scheduled pipelines and the paper's backbone substitution, run on demand.
# Run `prefect deploy` from the repository root: with no pull step here, Prefect records that
# directory as the code's location, so relative entrypoints and campaign paths resolve there.
name: parallelcbf
prefect-version: 3.9.4

build: null
push: null

deployments:
  - name: nightly-smoke
    description: The smoke campaign's whole pipeline, every night at 02:00 UTC.
    entrypoint: flows/pipeline.py:pipeline_flow
    tags: [parallelcbf, smoke]
    parameters:
      campaign: campaigns/smoke.yaml
      runs_dir: runs
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
        active: true
    work_pool:
      name: parallelcbf-process
      work_queue_name: default

  - name: weekly-paper
    description: The paper's 50,000-attempt campaign, every Sunday at 03:00 UTC.
    entrypoint: flows/pipeline.py:pipeline_flow
    tags: [parallelcbf, paper]
    parameters:
      campaign: campaigns/paper.yaml
      runs_dir: runs
    schedules:
      - cron: "0 3 * * 0"
        timezone: UTC
        active: true
    work_pool:
      name: parallelcbf-process
      work_queue_name: default

  - name: substitution-paper
    description: The paper's backbone substitution (Table 3) at its sizes, on demand (no
      schedule; `prefect deployment run substitution/substitution-paper`), docs/substitution.md.
    entrypoint: flows/substitution.py:substitution_flow
    tags: [parallelcbf, paper, substitution]
    parameters:
      campaign: campaigns/substitution-paper.yaml
      runs_dir: runs
    schedules: []
    work_pool:
      name: parallelcbf-process
      work_queue_name: default
