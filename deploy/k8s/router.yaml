# The Zenoh router every agent and the monitor connect to (client mode), and its Service.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dat-router
  labels:
    app.kubernetes.io/name: dat-runtime
    app.kubernetes.io/component: router
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: dat-runtime
      app.kubernetes.io/component: router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dat-runtime
        app.kubernetes.io/component: router
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: router
          image: dat-runtime:runtime
          imagePullPolicy: IfNotPresent
          args: ["router"]
          env:
            - name: DAT_LISTEN
              value: tcp/0.0.0.0:7447
            # Zenoh's own log: errors, such as a session closed because its queue stayed full
            - name: RUST_LOG
              value: error
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          livenessProbe:
            exec:
              command: ["dat-runtime", "health"]
            initialDelaySeconds: 10
            periodSeconds: 10
            timeoutSeconds: 5
          resources:
            requests: {cpu: 100m, memory: 128Mi}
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
---
apiVersion: v1
kind: Service
metadata:
  name: dat-router
  labels:
    app.kubernetes.io/name: dat-runtime
    app.kubernetes.io/component: router
spec:
  selector:
    app.kubernetes.io/name: dat-runtime
    app.kubernetes.io/component: router
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP
