# The swarm's Zenoh router and the Service agents connect to (tcp/dorl-router:7447).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dorl-router
  labels: { app: dorl-router }
spec:
  replicas: 1
  selector:
    matchLabels: { app: dorl-router }
  template:
    metadata:
      labels: { app: dorl-router }
    spec:
      containers:
        - name: router
          image: dorl-runtime:latest
          args: ["router", "--listen", "tcp/0.0.0.0:7447"]
          envFrom:
            - secretRef: { name: dorl-swarm-credentials }
          ports:
            - { name: zenoh, containerPort: 7447 }
          resources:
            requests: { cpu: 250m, memory: 128Mi }
---
apiVersion: v1
kind: Service
metadata:
  name: dorl-router
spec:
  selector: { app: dorl-router }
  ports:
    - { name: zenoh, port: 7447, targetPort: zenoh }
