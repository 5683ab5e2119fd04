# The agents: a StatefulSet whose pod index is the agent id (pod dat-agent-3 is agent 3).
# replicas must equal the config's number of agents (4 in the paper example).  The pods start
# together (Parallel) and wait for each other, the router and the monitor.
#
# A finished agent exits 0 and, as StatefulSet pods do, is restarted; once the monitor Job has
# completed, remove the agents:  kubectl delete -f deploy/k8s/agents.yaml
apiVersion: v1
kind: Service
metadata:
  name: dat-agents  # headless: the StatefulSet's network identity, no ports published
  labels:
    app.kubernetes.io/name: dat-runtime
    app.kubernetes.io/component: agent
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: dat-runtime
    app.kubernetes.io/component: agent
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dat-agent
  labels:
    app.kubernetes.io/name: dat-runtime
    app.kubernetes.io/component: agent
spec:
  serviceName: dat-agents
  replicas: 4
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/name: dat-runtime
      app.kubernetes.io/component: agent
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dat-runtime
        app.kubernetes.io/component: agent
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      terminationGracePeriodSeconds: 20
      containers:
        - name: agent
          image: dat-runtime:runtime
          imagePullPolicy: IfNotPresent
          args: ["agent"]
          envFrom:
            - configMapRef:
                name: dat-run
          env:
            # the pod index label (Kubernetes 1.28+); on older clusters use
            # DAT_ID=hostname instead: the ordinal at the end of the pod's name
            - name: DAT_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.labels['apps.kubernetes.io/pod-index']
            - name: DAT_EXPECT_MONITOR
              value: "true"
          startupProbe:  # waiting for the neighbours and the monitor is healthy, and bounded
            exec:
              command: ["dat-runtime", "health"]
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 12
          livenessProbe:  # the agent loop advances: its heartbeat file stays fresh
            exec:
              command: ["dat-runtime", "health"]
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests: {cpu: 250m, memory: 192Mi}
            limits: {memory: 512Mi}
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
