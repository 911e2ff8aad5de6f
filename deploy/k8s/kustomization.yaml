# slearn on Kubernetes: `kubectl apply -k deploy/k8s` (image: build deploy/Dockerfile and
# push it where the cluster pulls from, then set `images` below).
#
#     kubectl -n slearn scale deployment/world --replicas=8     # more workers
#     kubectl -n slearn logs deploy/planner -f
#
# world-acl.yaml (worlds with their own credentials, for the ACL) is not in this list:
# docs/security.md says when and how to use it.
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
