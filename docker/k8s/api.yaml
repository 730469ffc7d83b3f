# The retrieval/SQL API: a Deployment reading s3://mcrl-fleet/store (pulled into an emptyDir and
# refreshed every minute) behind a ClusterIP Service; probes on /healthz.
#
# The image is the one `make images` builds (push it to your registry and name it there); the
# command line is the compose file's API service, which is run by
# `tests/e2e/containers.rs`, `compose_serves_from_the_bucket_that_its_ingest_job_filled` (there on
# 127.0.0.1, here on 0.0.0.0 for the kubelet's probes; --work-dir is the emptyDir).
#
#   kubectl apply -f docker/k8s/api.yaml
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mcrl-api
  labels:
    app.kubernetes.io/name: mcrl
    app.kubernetes.io/component: api
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: mcrl
      app.kubernetes.io/component: api
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mcrl
        app.kubernetes.io/component: api
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: api
          image: mcrl:cpu
          args:
            - serve
            - --store
            - s3://mcrl-fleet/store
            - --work-dir
            - /cache
            - --addr
            - 0.0.0.0:8080
            - --pull-s
            - "60"
          ports:
            - name: http
              containerPort: 8080
          envFrom:
            - secretRef:
                name: mcrl-s3
          env:
            - name: AWS_REGION
              value: us-east-1
            - name: MCRL_TOKEN
              valueFrom:
                secretKeyRef:
                  name: mcrl-api
                  key: token
                  optional: true
          readinessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 3
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            initialDelaySeconds: 30
            periodSeconds: 15
            failureThreshold: 4
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            failureThreshold: 60
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              memory: 8Gi
          volumeMounts:
            - name: cache
              mountPath: /cache
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
      volumes:
        - name: cache
          emptyDir:
            sizeLimit: 50Gi
---
apiVersion: v1
kind: Service
metadata:
  name: mcrl-api
  labels:
    app.kubernetes.io/name: mcrl
    app.kubernetes.io/component: api
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: mcrl
    app.kubernetes.io/component: api
  ports:
    - name: http
      port: 80
      targetPort: http
