# Planner + Agent for every World it finds (liveliness), with a local library replica. It
# logs in as planner-p0: it mounts that identity's Secret (slearn-planner-p0) and the CA.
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
      automountServiceAccountToken: false
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: planner
          image: slearn
          args: ["planner", "--config", "/etc/slearn/auth/planner-p0.json5", "--world", "arm",
                 "--id", "p0", "--worlds", "all"]
          volumeMounts:
            - {name: auth, mountPath: /etc/slearn/auth, readOnly: true}
            - {name: tls, mountPath: /etc/slearn/tls, readOnly: true}
          resources:
            requests: {cpu: "1", memory: "1Gi"}
            limits: {memory: "8Gi"}
          securityContext: {runAsNonRoot: true, allowPrivilegeEscalation: false}
      volumes:
        - name: auth
          secret: {secretName: slearn-planner-p0, defaultMode: 288}  # 0440
        - name: tls
          configMap: {name: slearn-ca, defaultMode: 292}  # 0444: the CA certificate is public
