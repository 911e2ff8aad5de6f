# The Zenoh router (the embedded router of the slearn image, with deploy/zenoh/router.json5;
# zenohd reads the same file). Every other pod connects to the Service `router`:7447.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: router
  labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: router}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: router}
  template:
    metadata:
      labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: router}
    spec:
      containers:
        - name: router
          image: slearn
          args: ["router", "--config", "/etc/slearn/zenoh/router.json5"]
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          readinessProbe:
            tcpSocket: {port: 7447}
            periodSeconds: 5
          livenessProbe:
            tcpSocket: {port: 7447}
            periodSeconds: 20
          resources:
            requests: {cpu: "250m", memory: "128Mi"}
            limits: {memory: "1Gi"}
          securityContext:
            runAsNonRoot: true
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
---
# Inside the cluster. To let processes on other machines join (more worlds, a planner,
# `slearn status`), make this a LoadBalancer or NodePort, or add a second router outside
# that connects here (docs/deploy.md); use TLS then (docs/security.md).
apiVersion: v1
kind: Service
metadata:
  name: router
  labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: router}
spec:
  selector: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: router}
  ports:
    - name: zenoh
      port: 7447
      targetPort: 7447
      protocol: TCP
