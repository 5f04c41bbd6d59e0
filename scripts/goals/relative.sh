# Sourced by collect.sh and collect_multitask.sh: `relative` copies stdin to stdout with the
# caller's $repo and $runs prefixes removed from paths and any binary the command was run by,
# wherever it lay (this run's or an earlier copy's), written as `disco` — so committed files
# hold no absolute path of the machine that ran them.
relative() {
  sed -e "s#$repo/##g" -e "s#$runs/##g" -E -e 's#"command": "/[^" ]*/disco[^" /]* #"command": "disco #'
}
