# Prefect deployments of Shape Miner (`prefect deploy --all --prefect-file deploy/prefect.yaml` from the
# repository root). Work pools: `cpu` (the flow, acquisition, masks, embedding, clustering) and `gpu`
# (the same flow on a GPU worker, so its gpu-tagged reconstruction tasks run there). Create them once:
#   prefect work-pool create cpu --type process
#   prefect work-pool create gpu --type process
#   prefect concurrency-limit create gpu 1        # one reconstruction task per GPU at a time
# Workers: `prefect worker start --pool cpu` / `--pool gpu`, with the SHAPEMINER_* environment of
# deploy/shapeminer.env.example (catalogue on PostgreSQL, store on S3/MinIO).
name: shapeminer
prefect-version: 3.9.4

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: /opt/shapeminer

deployments:
  - name: mine-prompt-chair
    description: Mine chairs from Wikimedia Commons and Openverse every night (one run per day, named chair-<date>).
    entrypoint: flows/mining.py:mine_prompt
    parameters:
      prompt: chair
      # sources that answer anonymously (the public LAION kNN service is gone); quotas per source,
      # deduplicated across them. A self-hosted clip-retrieval back end or a local caption index
      # (SHAPEMINER_KNN_ENDPOINT, SHAPEMINER_CAPTION_INDEX) can be added: clip-retrieval:200, captions:200
      source: wikimedia:300,openverse:100
      num_images: 400
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
    work_pool:
      name: gpu
      work_queue_name: default
    concurrency_limit: 1
    tags: [mining, prompt]

  - name: mine-prompt-godzilla
    description: Mine Godzilla figures every Sunday.
    entrypoint: flows/mining.py:mine_prompt
    parameters:
      prompt: godzilla figure
      source: wikimedia:200,openverse:100
      num_images: 300
    schedules:
      - cron: "0 4 * * 0"
        timezone: UTC
    work_pool:
      name: gpu
      work_queue_name: default
    concurrency_limit: 1
    tags: [mining, prompt]

  - name: mine-prompt
    description: Mine any prompt on demand (POST /api/runs with a prompt that has no deployment of its own;
      prompt, source and num_images come with the run).
    entrypoint: flows/mining.py:mine_prompt
    work_pool:
      name: gpu
      work_queue_name: default
    tags: [mining, prompt]

  - name: mine-folder
    description: Mine a folder of photos (run on demand with path and name).
    entrypoint: flows/mining.py:mine_folder
    parameters:
      min_size: 5
    work_pool:
      name: cpu
      work_queue_name: default
    tags: [mining, folder]
