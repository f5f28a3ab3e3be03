//! The deployment files against the code: `deploy/docker-compose.yml`, `deploy/k8s/*.yaml`,
//! `deploy/nginx.conf` and `deploy/Dockerfile` may only name ports, HTTP paths, environment
//! variables and probes that the server really has. The lists come from the code: environment
//! variables from the clap definition of [`ConfigArgs`], paths from the generated OpenAPI
//! document, ports from the configured listen addresses; values are resolved and validated by
//! the server's own configuration code, and the probed paths are requested from a live server.
//! (Container images cannot be built here; this is what can be checked without them.)

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use clap::Args;
use sdpgd_server::config::{ConfigArgs, StoreChoice};
use serde_yaml_ng::Value as Yaml;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn read(rel: &str) -> String {
    std::fs::read_to_string(repo().join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

fn yaml(rel: &str) -> Yaml {
    let mut v: Yaml = serde_yaml_ng::from_str(&read(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"));
    v.apply_merge().unwrap_or_else(|e| panic!("{rel}: merge keys: {e}"));
    v
}

/// `SDPGD_*` variable → long flag, from the server's clap definition.
fn server_env() -> BTreeMap<String, String> {
    let cmd = ConfigArgs::augment_args(clap::Command::new("serve"));
    cmd.get_arguments()
        .filter_map(|a| Some((a.get_env()?.to_str()?.to_string(), a.get_long()?.to_string())))
        .collect()
}

/// Variables other than `SDPGD_*` that the deploy files may set, each with the source file that
/// reads it (checked below).
const OTHER_ENV: &[(&str, &str)] = &[("RUST_LOG", "server/src/telemetry.rs"), ("OPENBLAS_NUM_THREADS", "server/src/main.rs")];

/// Resolve an environment through the server's own configuration code (as flags, so that the
/// test's process environment stays untouched); the error names the setting.
fn resolve(env: &BTreeMap<String, String>, what: &str) -> sdpgd_server::Config {
    let flags = server_env();
    let mut argv = vec!["serve".to_string()];
    for (k, v) in env {
        if let Some(long) = flags.get(k) {
            argv.push(format!("--{long}={v}"));
        }
    }
    let cmd = ConfigArgs::augment_args(clap::Command::new("serve").no_binary_name(false));
    let m = cmd.try_get_matches_from(&argv).unwrap_or_else(|e| panic!("{what}: {e}"));
    let args = <ConfigArgs as clap::FromArgMatches>::from_arg_matches(&m).unwrap();
    args.resolve().unwrap_or_else(|e| panic!("{what}: {e:#}"))
}

fn check_env_names(env: &BTreeMap<String, String>, what: &str) {
    let known = server_env();
    for k in env.keys() {
        if k.starts_with("SDPGD_") {
            assert!(known.contains_key(k), "{what}: {k} is not a server setting (known: {:?})", known.keys().collect::<Vec<_>>());
        } else {
            let Some((_, file)) = OTHER_ENV.iter().find(|(n, _)| n == k) else { panic!("{what}: unknown variable {k}") };
            let reader = match k.as_str() {
                // tracing-subscriber's EnvFilter::try_from_default_env reads RUST_LOG.
                "RUST_LOG" => "try_from_default_env",
                other => other,
            };
            assert!(read(file).contains(reader), "{what}: {k} is not read by {file}");
        }
    }
}

fn str_map(v: &Yaml) -> BTreeMap<String, String> {
    v.as_mapping()
        .map(|m| {
            m.iter()
                .map(|(k, v)| {
                    let val = match v {
                        Yaml::String(s) => s.clone(),
                        Yaml::Number(n) => n.to_string(),
                        Yaml::Bool(b) => b.to_string(),
                        other => panic!("non-scalar value {other:?}"),
                    };
                    (k.as_str().unwrap().to_string(), val)
                })
                .collect()
        })
        .unwrap_or_default()
}

/// `${VAR:-default}` → `default` (compose interpolation of the values in the file).
fn interpolate(s: &str) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find("${") {
        out.push_str(&rest[..i]);
        let end = rest[i..].find('}').map(|e| i + e).expect("closed ${");
        let inner = &rest[i + 2..end];
        out.push_str(inner.split_once(":-").map(|(_, d)| d).unwrap_or(""));
        rest = &rest[end + 1..];
    }
    out.push_str(rest);
    out
}

fn openapi_get_paths() -> BTreeSet<String> {
    let doc = sdpgd_server::rest::openapi_value();
    doc["paths"].as_object().unwrap().iter().filter(|(_, ops)| ops.get("get").is_some()).map(|(p, _)| p.clone()).collect()
}

fn url_path_and_port(url: &str) -> (String, u16) {
    let rest = url.split_once("://").map(|(_, r)| r).unwrap_or(url);
    let (hostport, path) = rest.split_once('/').map(|(h, p)| (h, format!("/{p}"))).unwrap_or((rest, "/".into()));
    let port = hostport.rsplit_once(':').map(|(_, p)| p.parse().expect("port")).unwrap_or(80);
    (path, port)
}

/// The config table of `server/src/config.rs`'s module doc and the clap definition name the same variables.
#[test]
fn the_config_doc_table_lists_exactly_the_settings_the_server_reads() {
    let src = read("server/src/config.rs");
    let documented: BTreeSet<String> = src
        .lines()
        .filter(|l| l.starts_with("//! | `"))
        .filter_map(|l| l.split('|').nth(2).map(|c| c.trim().trim_matches('`').to_string()))
        .filter(|v| v.starts_with("SDPGD_"))
        .collect();
    let read_by_server: BTreeSet<String> = server_env().into_keys().filter(|k| k != "SDPGD_CONFIG").collect();
    assert_eq!(documented, read_by_server);
    // deploy/README.md names only real settings.
    for word in read("deploy/README.md").split(|c: char| !(c.is_ascii_alphanumeric() || c == '_')) {
        if word.starts_with("SDPGD_") {
            assert!(server_env().contains_key(word), "deploy/README.md names {word}, which the server does not read");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn compose_file_names_only_real_settings_ports_and_paths() {
    let c = yaml("deploy/docker-compose.yml");
    let services = c["services"].as_mapping().expect("services");
    let paths = openapi_get_paths();
    let mut replicas = Vec::new();
    let mut probed = BTreeSet::new();
    for (name, svc) in services {
        let name = name.as_str().unwrap();
        let is_server = svc["command"].as_sequence().is_some_and(|c| c.first().and_then(|v| v.as_str()) == Some("serve"));
        if !is_server {
            continue;
        }
        let env: BTreeMap<String, String> = str_map(&svc["environment"]).into_iter().map(|(k, v)| (k, interpolate(&v))).collect();
        check_env_names(&env, &format!("compose service {name}"));
        let cfg = resolve(&env, &format!("compose service {name}"));
        assert!(matches!(cfg.store_choice().unwrap(), StoreChoice::Postgres(_)), "{name}: replicas share PostgreSQL");
        let test: Vec<&str> = svc["healthcheck"]["test"].as_sequence().expect("healthcheck").iter().filter_map(|v| v.as_str()).collect();
        let url = test.iter().find(|a| a.starts_with("http")).expect("healthcheck URL");
        let (path, port) = url_path_and_port(url);
        assert!(paths.contains(&path), "{name}: healthcheck path {path} is not a route");
        assert_eq!(port, cfg.http_addr.port(), "{name}: healthcheck port");
        probed.insert(path);
        replicas.push((name.to_string(), cfg));
    }
    assert!(replicas.len() >= 2, "two or more replicas: {:?}", replicas.iter().map(|r| &r.0).collect::<Vec<_>>());
    // PostgreSQL: the URL's user, password and database are the ones the postgres service creates.
    let pg = &services.get("postgres").expect("postgres service")["environment"];
    let pg = str_map(pg);
    for (_, cfg) in &replicas {
        let url = cfg.database_url.clone().unwrap();
        let expect = format!("postgres://{}:{}@postgres:5432/{}", pg["POSTGRES_USER"], pg["POSTGRES_PASSWORD"], pg["POSTGRES_DB"]);
        assert_eq!(url, expect);
    }
    // The gateway forwards to the replicas' real ports and publishes its own listen ports.
    let nginx = read("deploy/nginx.conf");
    for (name, cfg) in &replicas {
        assert!(nginx.contains(&format!("server {name}:{};", cfg.http_addr.port())), "nginx: {name} HTTP upstream");
        assert!(nginx.contains(&format!("server {name}:{};", cfg.grpc_addr.port())), "nginx: {name} gRPC upstream");
    }
    let listens: BTreeSet<u16> = nginx
        .lines()
        .filter_map(|l| l.trim().strip_prefix("listen "))
        .map(|l| l.trim_end_matches(';').split_whitespace().next().unwrap().parse().unwrap())
        .collect();
    let gw = &services.get("gateway").expect("gateway")["ports"];
    for p in gw.as_sequence().unwrap() {
        let p = p.as_str().unwrap();
        let container: u16 = p.rsplit(':').next().unwrap().parse().unwrap();
        assert!(listens.contains(&container), "gateway publishes {p} but nginx listens on {listens:?}");
    }
    assert!(nginx.contains("${SDPGD_AUTH_TOKEN}") == services.get("gateway").unwrap()["environment"].get("SDPGD_AUTH_TOKEN").is_some());
    // The load client: `sdpgd load` with flags the client has, against a gateway port.
    let load = services.get("load-client").expect("load-client");
    let cmd: Vec<&str> = load["command"].as_sequence().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert_eq!(cmd[0], "load");
    let client_main = read("client/src/main.rs");
    for flag in cmd.iter().filter_map(|a| a.strip_prefix("--")) {
        let field = flag.replace('-', "_");
        assert!(client_main.contains(&format!("    {field}: ")), "`sdpgd load --{flag}`: no such option in client/src/main.rs");
    }
    let server = cmd.windows(2).find(|w| w[0] == "--server").map(|w| w[1]).expect("--server");
    let (_, port) = url_path_and_port(server);
    assert!(server.contains("//gateway:") && listens.contains(&port), "load client targets {server}");
    assert!(load.get("environment").is_none_or(|e| str_map(e).keys().all(|k| !k.starts_with("SDPGD_") || client_main.contains(k.as_str()))));
    // Every probed path answers on a live server.
    probe_live(&probed).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kubernetes_manifests_name_only_real_settings_ports_paths_and_probes() {
    let dir = repo().join("deploy/k8s");
    let mut docs: BTreeMap<String, Yaml> = BTreeMap::new();
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "yaml") {
            let rel = format!("deploy/k8s/{}", p.file_name().unwrap().to_str().unwrap());
            docs.insert(rel.clone(), yaml(&rel));
        }
    }
    let kind = |k: &str| docs.values().find(|d| d["kind"].as_str() == Some(k)).unwrap_or_else(|| panic!("no {k}"));
    // The kustomization lists every manifest.
    let listed: BTreeSet<String> =
        kind("Kustomization")["resources"].as_sequence().unwrap().iter().map(|r| format!("deploy/k8s/{}", r.as_str().unwrap())).collect();
    let present: BTreeSet<String> = docs.keys().filter(|k| !k.ends_with("kustomization.yaml")).cloned().collect();
    assert_eq!(listed, present);

    // ConfigMap + Secret = the container's environment, resolved by the server's config code.
    let mut env = str_map(&kind("ConfigMap")["data"]);
    env.extend(str_map(&kind("Secret")["stringData"]));
    check_env_names(&env, "ConfigMap/Secret");
    let cfg = resolve(&env, "ConfigMap/Secret");
    assert!(matches!(cfg.store_choice().unwrap(), StoreChoice::Postgres(_)), "replicas share PostgreSQL");
    assert!(cfg.auth_token.is_some(), "authentication is on in the deployment");

    let dep = kind("Deployment");
    let spec = &dep["spec"]["template"]["spec"];
    let c = &spec["containers"][0];
    let sources: Vec<String> =
        c["envFrom"].as_sequence().unwrap().iter().flat_map(|s| s.as_mapping().unwrap().values().map(|r| r["name"].as_str().unwrap().to_string())).collect();
    assert!(sources.contains(&kind("ConfigMap")["metadata"]["name"].as_str().unwrap().to_string()));
    assert!(sources.contains(&kind("Secret")["metadata"]["name"].as_str().unwrap().to_string()));
    if let Some(extra) = c.get("env").and_then(|e| e.as_sequence()) {
        let extra: BTreeMap<String, String> =
            extra.iter().map(|e| (e["name"].as_str().unwrap().to_string(), e["value"].as_str().unwrap_or("").to_string())).collect();
        check_env_names(&extra, "Deployment env");
    }
    assert_eq!(c["args"][0].as_str(), Some("serve"));
    // Container ports are the configured listen ports.
    let ports: BTreeMap<String, u16> =
        c["ports"].as_sequence().unwrap().iter().map(|p| (p["name"].as_str().unwrap().to_string(), p["containerPort"].as_u64().unwrap() as u16)).collect();
    assert_eq!(ports.get("http"), Some(&cfg.http_addr.port()));
    assert_eq!(ports.get("grpc"), Some(&cfg.grpc_addr.port()));
    assert!(!cfg.http_addr.ip().is_loopback() && !cfg.grpc_addr.ip().is_loopback(), "pods listen beyond loopback");
    // Probes: readiness on /readyz (the store is reachable), liveness on /healthz (the process is
    // up: a database outage must not restart every pod).
    let paths = openapi_get_paths();
    let mut probed = BTreeSet::new();
    for (probe, expect) in [("readinessProbe", "/readyz"), ("livenessProbe", "/healthz")] {
        let get = &c[probe]["httpGet"];
        let path = get["path"].as_str().unwrap_or_else(|| panic!("{probe}: httpGet.path"));
        assert_eq!(path, expect, "{probe}");
        assert!(paths.contains(path), "{probe}: {path} is not a route");
        let port = match &get["port"] {
            Yaml::String(name) => *ports.get(name).unwrap_or_else(|| panic!("{probe}: no container port {name}")),
            Yaml::Number(n) => n.as_u64().unwrap() as u16,
            other => panic!("{probe}: port {other:?}"),
        };
        assert_eq!(port, cfg.http_addr.port(), "{probe} probes the HTTP port");
        probed.insert(path.to_string());
    }
    // Prometheus annotations.
    let ann = &dep["spec"]["template"]["metadata"]["annotations"];
    let mpath = ann["prometheus.io/path"].as_str().unwrap();
    assert!(paths.contains(mpath), "prometheus.io/path {mpath}");
    assert_eq!(ann["prometheus.io/port"].as_str().unwrap().parse::<u16>().unwrap(), cfg.http_addr.port());
    probed.insert(mpath.to_string());
    // Graceful shutdown fits in the termination grace period.
    let tgp = spec["terminationGracePeriodSeconds"].as_f64().unwrap();
    assert!(tgp > cfg.shutdown_grace_s + 5.0, "terminationGracePeriodSeconds {tgp} vs SDPGD_SHUTDOWN_GRACE_S {}", cfg.shutdown_grace_s);
    // Service targets named container ports; selectors match the pod labels.
    let svc = kind("Service");
    for p in svc["spec"]["ports"].as_sequence().unwrap() {
        let target = p["targetPort"].as_str().unwrap();
        assert!(ports.contains_key(target), "Service targetPort {target}");
    }
    let labels = &dep["spec"]["template"]["metadata"]["labels"];
    for sel in [&svc["spec"]["selector"], &kind("PodDisruptionBudget")["spec"]["selector"]["matchLabels"], &dep["spec"]["selector"]["matchLabels"]] {
        for (k, v) in sel.as_mapping().unwrap() {
            assert_eq!(&labels[k.as_str().unwrap()], v, "selector {k:?}");
        }
    }
    let hpa = kind("HorizontalPodAutoscaler");
    assert_eq!(hpa["spec"]["scaleTargetRef"]["name"], dep["metadata"]["name"]);
    assert!(hpa["spec"]["minReplicas"].as_u64().unwrap() >= 2);
    probe_live(&probed).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dockerfile_names_only_real_settings_ports_and_paths() {
    let d = read("deploy/Dockerfile");
    // ENV lines (continued with backslashes) → variables.
    let mut env = BTreeMap::new();
    let mut continued = false;
    for line in d.lines() {
        let l = line.trim();
        let body = match l.strip_prefix("ENV ") {
            Some(b) => b,
            None if continued => l,
            None => continue,
        };
        continued = body.ends_with('\\');
        for kv in body.trim_end_matches('\\').split_whitespace() {
            if let Some((k, v)) = kv.split_once('=') {
                env.insert(k.to_string(), v.to_string());
            }
        }
    }
    check_env_names(&env, "Dockerfile ENV");
    let cfg = resolve(&env, "Dockerfile ENV");
    let expose: BTreeSet<u16> =
        d.lines().filter_map(|l| l.strip_prefix("EXPOSE ")).flat_map(|l| l.split_whitespace().map(|p| p.parse::<u16>().unwrap())).collect();
    assert_eq!(expose, BTreeSet::from([cfg.http_addr.port(), cfg.grpc_addr.port()]));
    let hc = d.lines().skip_while(|l| !l.starts_with("HEALTHCHECK")).nth(1).expect("HEALTHCHECK CMD line");
    let url = hc.split_whitespace().find(|w| w.starts_with("http://")).expect("health URL");
    let (path, port) = url_path_and_port(url);
    assert!(openapi_get_paths().contains(&path));
    assert_eq!(port, cfg.http_addr.port());
    let addr: SocketAddr = env["SDPGD_HTTP_ADDR"].parse().unwrap();
    assert!(addr.ip().is_unspecified());
    probe_live(&BTreeSet::from([path])).await;
}

/// GET each path on a live in-process server (embedded store): each answers 200.
async fn probe_live(paths: &BTreeSet<String>) {
    let s = common::TestServer::start(|c| c.auth_token = Some("secret".into())).await;
    for p in paths {
        let r = reqwest::get(format!("{}{p}", s.http)).await.unwrap();
        assert_eq!(r.status(), 200, "{p} (probes send no token)");
    }
    s.stop().await;
}
