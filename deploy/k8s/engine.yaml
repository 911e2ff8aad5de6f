# The S-Learning Engine: the library's single writer, its journal and snapshots on a
# persistent volume. Exactly one replica, replaced with Recreate (never two at once). It
# logs in as engine-main: it mounts that identity's Secret (slearn-engine-main) and the CA.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: library
  labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: engine}
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests: {storage: 10Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: engine
  labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: engine}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: engine}
  template:
    metadata:
      labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: engine}
    spec:
      # On SIGTERM the engine snapshots the library; give it time.
      terminationGracePeriodSeconds: 60
      automountServiceAccountToken: false
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: engine
          image: slearn
          args: ["engine", "--config", "/etc/slearn/auth/engine-main.json5", "--world", "arm",
                 "--data", "/var/lib/slearn/engine"]
          volumeMounts:
            - name: library
              mountPath: /var/lib/slearn/engine
            - {name: auth, mountPath: /etc/slearn/auth, readOnly: true}
            - {name: tls, mountPath: /etc/slearn/tls, readOnly: true}
          resources:
            requests: {cpu: "1", memory: "2Gi"}
            limits: {memory: "8Gi"}
          securityContext: {runAsNonRoot: true, allowPrivilegeEscalation: false}
      volumes:
        - name: library
          persistentVolumeClaim: {claimName: library}
        - name: auth
          secret: {secretName: slearn-engine-main, defaultMode: 288}  # 0440
        - name: tls
          configMap: {name: slearn-ca, defaultMode: 292}  # 0444: the CA certificate is public
