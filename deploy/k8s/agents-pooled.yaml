# Pooled agents (docs/scaling.md): a StatefulSet whose pod p hosts a slice of K agents on one Zenoh
# session, agents p·K … p·K + K − 1 (DAT_IDS=hostname:K; pod dat-agent-pool-3 hosts 750-999 with
# K = 250).  Use it instead of agents.yaml, with replicas × K ≥ N and (replicas − 1) × K < N, the
# config's number of agents; the ConfigMap dat-run (config.yaml) must then describe that graph,
# for every process of the run (the monitor too), e.g.
#   DAT_SET: '["graph={kind=''geometric'', agents=1000, radius=0.07, seed=2}", ...]'
# A pod that hosts no agent of the graph, or an agent another process already runs, exits with
# one line saying so; an agent nobody hosts makes its neighbours' pods fail their start after
# runtime.ready_timeout_s, naming it.
#
# A finished pod exits 0 and, as StatefulSet pods do, is restarted; once the monitor Job has
# completed, remove them:  kubectl delete -f deploy/k8s/agents-pooled.yaml
apiVersion: v1
kind: Service
metadata:
  name: dat-agent-pools  # headless: the StatefulSet's network identity, no ports published
  labels:
    app.kubernetes.io/name: dat-runtime
    app.kubernetes.io/component: agent-pool
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: dat-runtime
    app.kubernetes.io/component: agent-pool
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dat-agent-pool
  labels:
    app.kubernetes.io/name: dat-runtime
    app.kubernetes.io/component: agent-pool
spec:
  serviceName: dat-agent-pools
  replicas: 4
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/name: dat-runtime
      app.kubernetes.io/component: agent-pool
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dat-runtime
        app.kubernetes.io/component: agent-pool
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      terminationGracePeriodSeconds: 20
      containers:
        - name: agents
          image: dat-runtime:runtime
          imagePullPolicy: IfNotPresent
          args: ["agent"]
          envFrom:
            - configMapRef:
                name: dat-run
          env:
            - name: DAT_IDS  # the slice of this pod's ordinal (the end of its host name)
              value: "hostname:250"
            - name: DAT_EXPECT_MONITOR
              value: "true"
          startupProbe:  # waiting for the neighbours and the monitor is healthy, and bounded
            exec:
              command: ["dat-runtime", "health"]
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 24
          livenessProbe:  # the pool's loop advances: its heartbeat file stays fresh
            exec:
              command: ["dat-runtime", "health"]
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          resources:  # 250 agents: about 80 MB resident and half a core at 20 steps/s
            requests: {cpu: 500m, memory: 256Mi}
            limits: {memory: 768Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - {name: tmp, mountPath: /tmp}
            - {name: shm, mountPath: /dev/shm}
      volumes:
        - name: tmp
          emptyDir: {}
        - name: shm  # Zenoh needs a writable /dev/shm
          emptyDir: {medium: Memory, sizeLimit: 64Mi}
