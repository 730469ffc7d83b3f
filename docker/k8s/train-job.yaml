# Training on one GPU (several: train-ddp.yaml). The store is
# pulled into the pod, the model trained there, and the model folder and embeddings pushed back
# to s3://mcrl-fleet/store.
#
# The image is the one `make images` builds (push it to your registry and name it there; for a
# GPU see docker/Dockerfile.trainer). Its command line with --device cpu and a tiny model is
# run by `tests/e2e/containers.rs`, `images_ingest_train_embed_and_serve_as_the_host_does`
# (train then embed in the trainer image, as its non-root user); on an s3:// store by
# tests/e2e/object_store.rs (`train_and_eval_on_an_s3_compatible_server`).
#
#   kubectl apply -f docker/k8s/train-job.yaml
apiVersion: batch/v1
kind: Job
metadata:
  name: mcrl-train
  labels:
    app.kubernetes.io/name: mcrl
    app.kubernetes.io/component: train
spec:
  backoffLimit: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mcrl
        app.kubernetes.io/component: train
    spec:
      restartPolicy: Never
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
            - swin-t-run1
            - --vision
            - swin-t
            - --device
            - cuda
          envFrom:
            - secretRef:
                name: mcrl-s3
          env:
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
            # libtorch's data loaders and NCCL-free CUDA still want a real /dev/shm.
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
