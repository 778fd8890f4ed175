tree: negative_timeout
root:
  timeout:
    seconds: -1.0
    child: {skill: press}
