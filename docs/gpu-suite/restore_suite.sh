# on a new machine: put a suite that return_suite.sh sent back into /tmp from the carried parts (.carry/r*/ hold the
# files of one or more calls' $OUT: NAME.tar.part-NN and NAME.tar.sha256), checking every part first:
#   bash docs/gpu-suite/restore_suite.sh NAME       then   RESUME=1 bash docs/gpu-suite/train_bg.sh PLAN /tmp/NAME END
NAME=${1:?suite name}
mkdir -p /tmp/rparts && for d in .carry/r*/; do [ -d "$d" ] && cp $d$NAME.tar.* /tmp/rparts/ 2>/dev/null; done
cd /tmp/rparts && test -f $NAME.tar.sha256 || { echo "no $NAME.tar.sha256 carried"; exit 3; }
sha256sum -c --quiet $NAME.tar.sha256 || { echo "parts of $NAME missing or altered"; exit 3; }
rm -rf /tmp/$NAME && cat $(cut -d' ' -f3 $NAME.tar.sha256 | sort) | tar x -C /tmp && echo "restored /tmp/$NAME:" \
  && ls /tmp/$NAME
