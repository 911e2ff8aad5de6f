# slearn on Kubernetes, authenticated (TLS, a password per identity, the ACL). Image: build
# deploy/Dockerfile and push it where the cluster pulls from, then set `images` below.
#
#     python deploy/zenoh/acl/make_acl.py secrets /secure/slearn     # once, on a trusted machine
#     kubectl apply -f deploy/k8s/namespace.yaml
#     kubectl -n slearn apply -f /secure/slearn/kubernetes.yaml      # one Secret per identity
#     kubectl apply -k deploy/k8s
#     kubectl -n slearn logs deploy/planner -f
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: slearn
resources:
  - namespace.yaml
  - router.yaml
  - engine.yaml
  - planner.yaml
  - world.yaml
images:
  - name: slearn
    newName: slearn
    newTag: latest
