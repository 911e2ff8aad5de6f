# Planner + Agent for every World it finds (liveliness), with a local library replica.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: planner
  labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: planner}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: planner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: planner}
    spec:
      containers:
        - name: planner
          image: slearn
          args: ["planner", "--config", "/etc/slearn/zenoh/client.json5", "--world", "arm",
                 "--id", "p0", "--worlds", "all"]
          resources:
            requests: {cpu: "1", memory: "1Gi"}
            limits: {memory: "8Gi"}
          securityContext: {runAsNonRoot: true, allowPrivilegeEscalation: false}
