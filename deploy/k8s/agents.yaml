# Agents as a StatefulSet: pod dorl-agent-<i> is agent <i> (`--id auto` reads the ordinal from
# the host name), so an agent that is rescheduled comes back with the same id and plans.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dorl-agent
spec:
  serviceName: dorl-agent
  replicas: 16
  podManagementPolicy: Parallel  # agents self-organise; no start order is needed
  selector:
    matchLabels: { app: dorl-agent }
  template:
    metadata:
      labels: { app: dorl-agent }
    spec:
      containers:
        - name: agent
          image: dorl-runtime:latest
          # The lean agent entry point (`dorl agent`'s options without the rest of the CLI): ~60 MB.
          command: ["python", "-m", "dorl_runtime.agent"]
          args: ["--id", "auto", "--connect", "tcp/dorl-router:7447", "--swarm", "demo",
                 "--dataset", "/data"]
          envFrom:
            - secretRef: { name: dorl-swarm-credentials }
          volumeMounts:
            - { name: dataset, mountPath: /data, readOnly: true }
          resources:
            requests: { cpu: 100m, memory: 96Mi }
            limits: { memory: 160Mi }
      volumes:
        - name: dataset
          persistentVolumeClaim: { claimName: dorl-dataset }
---
# Headless service: stable DNS names for the StatefulSet's pods.
apiVersion: v1
kind: Service
metadata:
  name: dorl-agent
spec:
  clusterIP: None
  selector: { app: dorl-agent }
