# Sharded ingest as a Kubernetes Indexed Job: pod i runs `mcrl ingest --shard i/N`, which takes a
# deterministic 1/N of the logs by log id. Pods publish each log to the bucket with its catalog
# row last, so the union of shards is consistent; a failed index is retried on its own
# (backoffLimitPerIndex) and skips the logs already in the catalog.
#
# The image is the one `make images` builds (push it to your registry and name it there); the
# command line, without --shard, is the compose file's ingest job, which is run by
# `tests/e2e/containers.rs`, `compose_serves_from_the_bucket_that_its_ingest_job_filled`;
# --shard's split is tested by tests/e2e/ingest_behaviour.rs
# (`shards_take_disjoint_shares_whose_union_is_everything`).
#
#   kubectl apply -f docker/k8s/ingest-job.yaml
apiVersion: batch/v1
kind: Job
metadata:
  name: mcrl-ingest
  labels:
    app.kubernetes.io/name: mcrl
    app.kubernetes.io/component: ingest
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 2
  maxFailedIndexes: 8
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mcrl
        app.kubernetes.io/component: ingest
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: ingest
          image: mcrl:cpu
          # JOB_COMPLETION_INDEX is set by the Job controller in every pod of an Indexed Job.
          args:
            - ingest
            - /logs
            - --store
            - s3://mcrl-fleet/store
            - --shard
            - $(JOB_COMPLETION_INDEX)/8
            - --work-dir
            - /work
            - --json
          envFrom:
            - secretRef:
                name: mcrl-s3
          env:
            - name: AWS_REGION
              value: us-east-1
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 8Gi
          volumeMounts:
            - name: logs
              mountPath: /logs
              readOnly: true
            - name: work
              mountPath: /work
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
      volumes:
        # The recorded bags/MCAP files, e.g. an NFS or CSI volume shared read-only by all pods.
        - name: logs
          persistentVolumeClaim:
            claimName: fleet-logs
            readOnly: true
        - name: work
          emptyDir: {}
