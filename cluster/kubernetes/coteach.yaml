# coteach on Kubernetes: a coordinator Job, a headless Service in front of it, and an Indexed Job of
# COTEACH_PEERS peers (the completion index is the rank), CURVE keys from two Secrets.
#   coteach keys generate keys --peers 2
#   kubectl create secret generic coteach-coordinator-keys --from-file=keys/coordinator.key_secret \
#       --from-file=keys/coordinator.key --from-file=keys/allowed/
#   kubectl create secret generic coteach-peer-keys --from-file=keys/coordinator.key \
#       --from-file=keys/peer0.key_secret --from-file=keys/peer1.key_secret
#   kubectl apply -f cluster/kubernetes/coteach.yaml
# Another number of peers: change COTEACH_PEERS (both Jobs), completions and parallelism together.
# The image: docker/Dockerfile (or Dockerfile.cuda); push it where the cluster pulls from. docs/cluster.md
# ("Kubernetes") explains every field that matters.
apiVersion: v1
kind: Service
metadata:
  name: coteach-coordinator
  labels: {app.kubernetes.io/name: coteach, app.kubernetes.io/component: coordinator}
spec:
  clusterIP: None                 # headless: the name resolves to the coordinator pod's address
  publishNotReadyAddresses: true  # resolvable as soon as the pod has an address; peers retry until it listens
  selector: {app.kubernetes.io/name: coteach, app.kubernetes.io/component: coordinator}
  ports:
    - name: coteach
      port: 5555
      targetPort: 5555
      protocol: TCP
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: coteach-run
  labels: {app.kubernetes.io/name: coteach}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 1Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: coteach-coordinator
  labels: {app.kubernetes.io/name: coteach, app.kubernetes.io/component: coordinator}
spec:
  backoffLimit: 3                 # a failed coordinator is started again and resumes its run (the PVC)
  template:
    metadata:
      labels: {app.kubernetes.io/name: coteach, app.kubernetes.io/component: coordinator}
    spec:
      restartPolicy: OnFailure
      terminationGracePeriodSeconds: 120   # SIGTERM: finish the step, checkpoint, stop the peers
      securityContext: {runAsUser: 1000, runAsGroup: 1000, runAsNonRoot: true, fsGroup: 1000}
      containers:
        - name: coordinator
          image: coteach:latest
          imagePullPolicy: IfNotPresent
          args: ["coordinator"]
          env:
            - {name: COTEACH_CONFIG, value: demo.yaml}
            - {name: COTEACH_PEERS, value: "2"}
            - {name: COTEACH_PORT, value: "5555"}
            - {name: COTEACH_KEYS, value: /keys}
            - {name: COTEACH_RUN_DIR, value: /work/run}
            - {name: COTEACH_SET, value: ""}
          ports:
            - {name: coteach, containerPort: 5555, protocol: TCP}
          readinessProbe:
            tcpSocket: {port: coteach}
            periodSeconds: 5
          resources:
            requests: {cpu: "1", memory: 1Gi}
          volumeMounts:
            - {name: keys, mountPath: /keys, readOnly: true}
            - {name: run, mountPath: /work/run}
      volumes:
        - name: keys
          secret: {secretName: coteach-coordinator-keys, defaultMode: 0440}
        - name: run
          persistentVolumeClaim: {claimName: coteach-run}
---
apiVersion: batch/v1
kind: Job
metadata:
  name: coteach-peers
  labels: {app.kubernetes.io/name: coteach, app.kubernetes.io/component: peer}
spec:
  completionMode: Indexed         # JOB_COMPLETION_INDEX (0..completions-1) is the peer's rank
  completions: 2
  parallelism: 2
  backoffLimit: 6
  template:
    metadata:
      labels: {app.kubernetes.io/name: coteach, app.kubernetes.io/component: peer}
    spec:
      restartPolicy: OnFailure    # a crashed peer restarts in its pod (same rank, same checkpoint files)
      terminationGracePeriodSeconds: 120   # SIGTERM: LEAVE, the coordinator checkpoints the step and stops the run
      securityContext: {runAsUser: 1000, runAsGroup: 1000, runAsNonRoot: true, fsGroup: 1000}
      containers:
        - name: peer
          image: coteach:latest
          imagePullPolicy: IfNotPresent
          args: ["worker"]
          env:
            - {name: COTEACH_COORDINATOR, value: coteach-coordinator}
            - {name: COTEACH_PORT, value: "5555"}
            - {name: COTEACH_PEERS, value: "2"}
            - {name: COTEACH_TASK, value: flow}
            - {name: COTEACH_KEYS, value: /keys}
            - {name: COTEACH_RUN_DIR, value: /work/peer}
            - {name: COTEACH_JOIN_TIMEOUT, value: "600"}
          resources:
            requests: {cpu: "1", memory: 2Gi}
            # GPU peers: image coteach:cuda, limits: {nvidia.com/gpu: 1}, and on the coordinator
            # COTEACH_SET: runtime.device=cuda (docs/cluster.md)
          volumeMounts:
            - {name: keys, mountPath: /keys, readOnly: true}
            - {name: peer, mountPath: /work/peer}
      volumes:
        - name: keys
          secret: {secretName: coteach-peer-keys, defaultMode: 0440}
        - name: peer
          emptyDir: {}            # survives container restarts, not a lost pod: see docs/cluster.md
