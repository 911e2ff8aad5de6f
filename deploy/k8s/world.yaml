# The World workers: interchangeable pods, `kubectl -n slearn scale deployment/world
# --replicas=N`. Each names itself after its pod (a unique name), and the planner picks a
# new world up by its liveliness token and notices one that goes away.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: world
  labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: world}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: world}
  template:
    metadata:
      labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: world}
    spec:
      containers:
        - name: world
          image: slearn
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef: {fieldPath: metadata.name}
          args: ["world", "--config", "/etc/slearn/zenoh/client.json5", "--world", "arm",
                 "--id", "$(POD_NAME)"]
          resources:
            requests: {cpu: "1", memory: "512Mi"}
            limits: {memory: "2Gi"}
          securityContext: {runAsNonRoot: true, allowPrivilegeEscalation: false}
