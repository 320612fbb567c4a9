# A funcbin dataset as a Kubernetes Indexed Job: pod K of N (JOB_COMPLETION_INDEX, set by
# Kubernetes; N from FUNCBIN_SHARD_COUNT, which must equal .spec.completions) makes the
# scenes i with i % N == K into one folder on a ReadWriteMany volume; the pod that finds
# every scene there writes dataset.json and annotations/. The bytes equal a one-machine run.
#
# Submit:
#   kubectl apply -f examples/kubernetes/dataset-job.yaml
#   (the image: any with funcbin installed, e.g. built from this repository with
#    `pip install .`; put its name under image:)
# Check:
#   kubectl get job funcbin-dataset            (COMPLETIONS 8/8 when done)
#   kubectl get pods -l job-name=funcbin-dataset
#   kubectl logs -l job-name=funcbin-dataset --prefix   (the last pod: "complete (N scenes)")
# A pod that fails is retried (backoffLimitPerIndex); --resume keeps its finished scenes.
# To change the number of pods, change completions AND FUNCBIN_SHARD_COUNT together, in a new
# folder (a folder's shards are fixed by the run that started it; see `funcbin dataset merge`).
#
# The volume's filesystem needs working file locks (flock: NFSv4, CephFS, ...).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: funcbin-datasets
spec:
  accessModes: [ReadWriteMany]      # pods on several nodes write the same folder
  resources:
    requests:
      storage: 50Gi
  # storageClassName: nfs-client    # a class that offers ReadWriteMany
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: funcbin-dataset-config
data:
  dataset.yaml: |
    # any funcbin dataset config (configs/datasets/*.yaml); keys it omits take the defaults
    parts: [rod_A, rod_B, rod_C, rod_D]
    parts_per_scene: [10, 15]
    scenes: 500
    seed: 2021
---
apiVersion: batch/v1
kind: Job
metadata:
  name: funcbin-dataset
spec:
  completionMode: Indexed
  completions: 8                    # N shards ...
  parallelism: 4                    # ... at most 4 pods at once
  backoffLimitPerIndex: 2           # Kubernetes >= 1.29; older: backoffLimit
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: dataset
          image: funcbin:latest
          command: [funcbin, dataset, --config, /config/dataset.yaml, --out, /data/dataset,
                    --workers, "2", --resume, --no-progress]
          env:
            - name: FUNCBIN_SHARD_COUNT
              value: "8"            # = completions
            - name: FUNCBIN_CACHE_ROOT
              value: /data          # collision hulls computed once, shared by the pods
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: config, mountPath: /config, readOnly: true}
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: funcbin-datasets
        - name: config
          configMap:
            name: funcbin-dataset-config
