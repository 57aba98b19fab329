# `stageact eval` split over a Kubernetes Indexed Job: pod K of N runs shard K/N (each cell's seeds
# in N contiguous blocks) and writes its JSON to the shared volume; `stageact eval merge` then
# combines them into one result with the tables. An episode's outcome depends only on its seed and
# cell, so the merged tables are those of one unsharded run.
#
#   kubectl apply -f eval-indexed-job.yaml
#   kubectl wait --for=condition=complete job/stageact-eval --timeout=2h
#   stageact eval merge /results/shard-*.json --out /results/eval.json
#
# The image holds the release binary (`cargo build --release`) and policy/models/; each pod uses
# 2 cores (the default --jobs is the cores it sees). Mesa's EGL (libegl1 libegl-mesa0
# libgl1-mesa-dri) renders the simulator's camera without a GPU.
apiVersion: batch/v1
kind: Job
metadata:
  name: stageact-eval
spec:
  completionMode: Indexed
  completions: 10
  parallelism: 10
  backoffLimit: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: eval
          image: registry.example.org/stageact-console:latest
          resources:
            requests: { cpu: "2", memory: 4Gi }
            limits: { cpu: "2", memory: 4Gi }
          command: ["/bin/sh", "-c"]
          args:
            - >-
              stageact eval
              --models policy/models/stageact_door.onnx,policy/models/act_door.onnx,policy/models/act_history_door.onnx
              --variant latched,no-latch,mixed --n 500 --seed 10000
              --shard ${JOB_COMPLETION_INDEX}/10
              --out /results/shard-${JOB_COMPLETION_INDEX}.json
          volumeMounts:
            - { name: results, mountPath: /results }
      volumes:
        - name: results
          persistentVolumeClaim: { claimName: stageact-eval-results }
