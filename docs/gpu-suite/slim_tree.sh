# leave the shipped registry (17.8 MiB of the 21.9 MiB working tree) out of what every device call carries, so that
# a call has ~59 MiB for data instead of ~41: the registry's files leave git's index (staged as untracked, not
# deleted) and go into .git/info/exclude; `off` puts both back. Nothing is committed either way.
#   bash docs/gpu-suite/slim_tree.sh on     (before the GPU session; training on the device does not read it)
#   bash docs/gpu-suite/slim_tree.sh off    (after it, before any commit)
set -e
cd "$(git rev-parse --show-toplevel)"
line=/yoeo_policies/pretrained/
case "$1" in
  on)  git rm -r -q --cached yoeo_policies/pretrained
       grep -qxF $line .git/info/exclude 2>/dev/null || echo $line >> .git/info/exclude ;;
  off) sed -i "\#^$line\$#d" .git/info/exclude
       git reset -q -- yoeo_policies/pretrained ;;
  *) echo "usage: slim_tree.sh on|off"; exit 2 ;;
esac
echo "carried tree: $(git ls-files -z --cached --others --exclude-standard | xargs -0 du -cb 2>/dev/null | tail -1 | cut -f1) bytes"
git status --short | head -3
