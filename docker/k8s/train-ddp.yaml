# Data-parallel training on two nodes, one GPU each (SPEC §10, docs/distributed.md): an Indexed
# Job of two pods, each one rank of one c10d group. torchrun's environment is set from the
# pod's completion index (RANK) and a headless Service that gives pod 0 a stable name
# (MASTER_ADDR). Rank 0 hosts the rendezvous store on MASTER_PORT and alone pushes the model
# and embeddings to s3://mcrl-fleet/store. For several GPUs a node, run
# `torchrun --nnodes 2 --nproc-per-node 8 --no-python mcrl-train train …` as the command
# instead, with torchrun's own rendezvous.
#
# The command line is run by `tests/e2e/distributed.rs`,
# `two_ranks_train_the_model_of_one_process_with_twice_the_batch` (two ranks on loopback); the
# manifest itself is parsed by `tests/e2e/containers.rs`. The image is the one `make images`
# builds (push it to your registry and name it there).
#
#   kubectl apply -f docker/k8s/train-ddp.yaml
apiVersion: v1
kind: Service
metadata:
  name: mcrl-train-ddp
  labels:
    app.kubernetes.io/name: mcrl
    app.kubernetes.io/component: train-ddp
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: mcrl
    app.kubernetes.io/component: train-ddp
  ports:
    - name: rendezvous
      port: 29500
---
apiVersion: batch/v1
kind: Job
metadata:
  name: mcrl-train-ddp
  labels:
    app.kubernetes.io/name: mcrl
    app.kubernetes.io/component: train-ddp
spec:
  completionMode: Indexed
  completions: 2
  parallelism: 2
  # A lost rank ends the whole run (its peers exit with an error naming it): no pod retries.
  backoffLimit: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mcrl
        app.kubernetes.io/component: train-ddp
    spec:
      restartPolicy: Never
      subdomain: mcrl-train-ddp
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: train
          image: mcrl:trainer
          args:
            - train
            - --store
            - s3://mcrl-fleet/store
            - --model-id
            - swin-t-ddp
            - --vision
            - swin-t
            - --device
            - cuda
            - --batch-size
            - "64"
            - --dist-timeout-s
            - "300"
          ports:
            - containerPort: 29500
              name: rendezvous
          envFrom:
            - secretRef:
                name: mcrl-s3
          env:
            - name: WORLD_SIZE
              value: "2"
            - name: RANK
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
            - name: LOCAL_RANK
              value: "0"
            - name: MASTER_ADDR
              value: mcrl-train-ddp-0.mcrl-train-ddp
            - name: MASTER_PORT
              value: "29500"
            - name: AWS_REGION
              value: us-east-1
            - name: MCRL_CACHE_DIR
              value: /cache
          resources:
            requests:
              cpu: "8"
              memory: 32Gi
            limits:
              nvidia.com/gpu: 1
              memory: 64Gi
          volumeMounts:
            - name: cache
              mountPath: /cache
            - name: shm
              mountPath: /dev/shm
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      volumes:
        - name: cache
          emptyDir: {}
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: 8Gi
