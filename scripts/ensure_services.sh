#!/usr/bin/env bash
# Start PostgreSQL and Redis on 127.0.0.1 if they are not already answering (the tests of the
# service layer need them). Safe to run repeatedly.
set -u
up() { (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }

if ! up 5432; then
  echo "starting PostgreSQL"
  if ls /etc/postgresql >/dev/null 2>&1; then
    pg_ctlcluster --skip-systemctl-redirect "$(ls /etc/postgresql | head -1)" main start || true
  else
    echo "PostgreSQL is not installed (apt-get install postgresql)" >&2
  fi
fi
if ! up 6379; then
  echo "starting Redis"
  if command -v redis-server >/dev/null; then
    mkdir -p /var/lib/redis /var/log/redis 2>/dev/null || true
    redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save "" --appendonly no \
      --dir /var/lib/redis --logfile /var/log/redis/ci.log || true
  else
    echo "Redis is not installed (apt-get install redis-server)" >&2
  fi
fi
# The dashboard's browser test drives Debian's Chromium and its matching driver (never a downloaded one).
if [ ! -x /usr/bin/chromium ] || [ ! -x /usr/bin/chromedriver ]; then
  if command -v apt-get >/dev/null; then
    echo "installing chromium and chromium-driver"
    sudo_=""
    [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null && sudo_="sudo"
    $sudo_ apt-get update -qq || true
    DEBIAN_FRONTEND=noninteractive $sudo_ apt-get install -y -qq chromium chromium-driver || true
  else
    echo "Chromium is not installed (Debian: apt-get install chromium chromium-driver)" >&2
  fi
fi
for port in 5432 6379; do
  for _ in $(seq 1 30); do up $port && break; sleep 0.5; done
  up $port || echo "warning: nothing answers on 127.0.0.1:$port" >&2
done
exit 0
