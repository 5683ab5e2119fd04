# The monitor: a Job that collects every agent's telemetry and writes the results directory to
# a volume claim (summary.json, trace.parquet).  Copy them out when it has completed:
#   kubectl wait --for=condition=complete job/dat-monitor --timeout=30m
#   kubectl cp (from a pod that mounts the claim), see deploy/README.md
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: dat-results
  labels:
    app.kubernetes.io/name: dat-runtime
    app.kubernetes.io/component: monitor
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 1Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: dat-monitor
  labels:
    app.kubernetes.io/name: dat-runtime
    app.kubernetes.io/component: monitor
spec:
  backoffLimit: 2
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dat-runtime
        app.kubernetes.io/component: monitor
    spec:
      restartPolicy: OnFailure
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001  # the claim is writable by the non-root user
      containers:
        - name: monitor
          image: dat-runtime:full  # it saves a Rerun recording: the full image has Rerun
          imagePullPolicy: IfNotPresent
          args: ["monitor"]
          envFrom:
            - configMapRef:
                name: dat-run
          env:
            - name: DAT_OUT
              value: /results/run
            - name: DAT_OVERWRITE
              value: "true"
            - name: DAT_RERUN
              value: save /results/run.rrd
            - name: HOME  # the root filesystem is read-only: caches go to /tmp
              value: /tmp
          livenessProbe:
            exec:
              command: ["dat-runtime", "health"]
            initialDelaySeconds: 20
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests: {cpu: 250m, memory: 256Mi}
            limits: {memory: 1Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - {name: results, mountPath: /results}
            - {name: tmp, mountPath: /tmp}
            - {name: shm, mountPath: /dev/shm}
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: dat-results
        - name: tmp
          emptyDir: {}
        - name: shm
          emptyDir: {medium: Memory, sizeLimit: 64Mi}
