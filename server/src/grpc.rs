//! gRPC transport (tonic, package `sdpgd.v1`): decode, authorise, call [`crate::ops`], encode.
//! `From` converts outgoing values, `TryFrom` incoming ones.

use std::pin::Pin;
use std::sync::Arc;

use futures::Stream;
use sdpgd_proto::v1 as pb;
use sdpgd_proto::v1::sdpgd_server::Sdpgd;
use tonic::{Request, Response, Status, Streaming};

use crate::error::{ApiError, decode_json, parse_json_text};
use crate::model::{JobEvent, JobStatus, JobView, RunModelRequest, RunModelView, RunState, RunSummary};
use crate::ops::{self, Ctx, ListJobsQuery, SubmitRequest};
use crate::runs::{Run, RunBatch};

/// The gRPC service.
pub struct GrpcService {
    ctx: Arc<Ctx>,
}

impl GrpcService {
    /// The service over `ctx`.
    pub fn new(ctx: Arc<Ctx>) -> Self {
        GrpcService { ctx }
    }
}

impl From<JobStatus> for pb::JobState {
    fn from(s: JobStatus) -> Self {
        match s {
            JobStatus::Accepted => pb::JobState::Accepted,
            JobStatus::Running => pb::JobState::Running,
            JobStatus::Successful => pb::JobState::Successful,
            JobStatus::Failed => pb::JobState::Failed,
            JobStatus::Dismissed => pb::JobState::Dismissed,
        }
    }
}

impl From<&JobView> for pb::JobStatus {
    fn from(j: &JobView) -> Self {
        pb::JobStatus {
            job_id: j.job_id.clone(),
            process_id: j.process_id.clone(),
            status: pb::JobState::from(j.status) as i32,
            message: j.message.clone(),
            created: j.created.clone(),
            started: j.started.clone().unwrap_or_default(),
            finished: j.finished.clone().unwrap_or_default(),
            updated: j.updated.clone(),
            progress: j.progress as u32,
            attempts: j.attempts,
            error: j.error.as_ref().map(|e| pb::JobError {
                message: e.message.clone(),
                code: e.code.clone(),
                r#type: e.type_uri.clone(),
                link: e.link.clone().unwrap_or_default(),
            }),
            runs: j.runs.clone(),
        }
    }
}

impl From<&RunSummary> for pb::RunSummary {
    fn from(r: &RunSummary) -> Self {
        pb::RunSummary {
            id: r.id.clone(),
            name: r.name.clone(),
            status: r.status.as_str().into(),
            samples: r.samples,
            batches: r.batches,
            created: r.created.clone(),
            updated: r.updated.clone(),
        }
    }
}

impl From<&JobEvent> for pb::JobEvent {
    fn from(e: &JobEvent) -> Self {
        pb::JobEvent { sequence: e.sequence, r#type: e.kind.clone(), data_json: e.data.to_string(), time: e.time.clone() }
    }
}

fn opt(s: String) -> Option<String> {
    if s.is_empty() { None } else { Some(s) }
}

impl TryFrom<pb::ListJobsRequest> for ListJobsQuery {
    type Error = ApiError;
    fn try_from(r: pb::ListJobsRequest) -> Result<Self, ApiError> {
        Ok(ListJobsQuery {
            status: opt(r.status).into_iter().collect(),
            types: Vec::new(),
            datetime: None,
            process_id: opt(r.process_id),
            run: opt(r.run),
            created_after: opt(r.created_after),
            created_before: opt(r.created_before),
            limit: if r.limit == 0 { None } else { Some(r.limit as usize) },
            cursor: opt(r.cursor),
        })
    }
}

impl TryFrom<pb::ExecuteRequest> for SubmitRequest {
    type Error = ApiError;
    fn try_from(r: pb::ExecuteRequest) -> Result<Self, ApiError> {
        if r.request_json.trim().is_empty() {
            return Err(ApiError::invalid("request_json", "empty; the execute request JSON is required"));
        }
        Ok(SubmitRequest {
            process_id: r.process_id,
            body: parse_json_text(r.request_json.as_bytes(), "request_json")?,
            idempotency_key: opt(r.idempotency_key),
            request_id: None,
        })
    }
}

/// A JSON text field decoded into `T` (a run, a batch, a model request), errors naming the
/// JSON path.
fn from_json<T: serde::de::DeserializeOwned>(text: &str, field: &str) -> Result<T, ApiError> {
    decode_json(parse_json_text(text.as_bytes(), field)?, "")
}

impl TryFrom<&RunModelView> for pb::RunModel {
    type Error = ApiError;
    fn try_from(v: &RunModelView) -> Result<Self, ApiError> {
        let internal = |e: serde_json::Error| ApiError::Internal(e.to_string());
        Ok(pb::RunModel {
            run: Some(pb::RunSummary::from(&v.run)),
            model_json: serde_json::to_string(&v.model).map_err(internal)?,
            identification_json: match &v.identification {
                Some(r) => serde_json::to_string(r).map_err(internal)?,
                None => String::new(),
            },
            identified_from: v.identified_from.clone().unwrap_or_default(),
        })
    }
}

/// Refuse a JSON payload over the body limit (RESOURCE_EXHAUSTED, as REST's 413). The transport
/// limit is set higher so that this precise error is what clients see.
fn check_size(len: usize, limit: usize, field: &str) -> Result<(), ApiError> {
    if len > limit {
        return Err(ApiError::TooLarge { field: field.into(), reason: format!("{len} bytes, over the limit of {limit} bytes (SDPGD_MAX_BODY_BYTES)") });
    }
    Ok(())
}

/// An error of the shared job-list parameters with the field named as in `ListJobsRequest`
/// (REST's `createdAfter` is `created_after` here).
fn proto_field_names(e: ApiError) -> ApiError {
    match e {
        ApiError::InvalidInput { field, reason } => {
            let field = match field.as_str() {
                "createdAfter" => "created_after".to_string(),
                "createdBefore" => "created_before".to_string(),
                "processID" => "process_id".to_string(),
                _ => field,
            };
            ApiError::InvalidInput { field, reason }
        }
        other => other,
    }
}

fn record<T>(rpc: &'static str, r: Result<T, ApiError>) -> Result<Response<T>, Status> {
    let code = match &r {
        Ok(_) => "OK".to_string(),
        Err(e) => format!("{:?}", e.grpc_code()),
    };
    metrics::counter!("sdpgd_grpc_requests_total", "rpc" => rpc, "code" => code).increment(1);
    r.map(Response::new).map_err(Status::from)
}

fn request_id<T>(req: &Request<T>) -> Option<String> {
    req.metadata().get("x-request-id").and_then(|v| v.to_str().ok()).map(str::to_string)
}

type EventStream = Pin<Box<dyn Stream<Item = Result<pb::JobEvent, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl Sdpgd for GrpcService {
    async fn list_processes(&self, _req: Request<pb::ListProcessesRequest>) -> Result<Response<pb::ListProcessesResponse>, Status> {
        let l = ops::list_processes();
        record(
            "ListProcesses",
            Ok(pb::ListProcessesResponse {
                processes: l
                    .processes
                    .into_iter()
                    .map(|p| pb::Process { id: p.id, title: p.title, description: p.description, version: p.version })
                    .collect(),
            }),
        )
    }

    async fn execute(&self, req: Request<pb::ExecuteRequest>) -> Result<Response<pb::JobStatus>, Status> {
        let rid = request_id(&req).or_else(|| Some(uuid::Uuid::new_v4().to_string()));
        let limit = self.ctx.config.max_body_bytes;
        let r = async {
            check_size(req.get_ref().request_json.len(), limit, "request_json")?;
            let mut sub = SubmitRequest::try_from(req.into_inner())?;
            sub.request_id = rid;
            let s = ops::submit_job(&self.ctx, sub).await?;
            Ok(pb::JobStatus::from(&s.job))
        }
        .await;
        record("Execute", r)
    }

    async fn get_job(&self, req: Request<pb::GetJobRequest>) -> Result<Response<pb::JobStatus>, Status> {
        let r = ops::get_job(&self.ctx, &req.into_inner().job_id).await.map(|j| pb::JobStatus::from(&j));
        record("GetJob", r)
    }

    async fn list_jobs(&self, req: Request<pb::ListJobsRequest>) -> Result<Response<pb::ListJobsResponse>, Status> {
        let r = async {
            let q = ListJobsQuery::try_from(req.into_inner())?;
            let l = ops::list_jobs(&self.ctx, q).await.map_err(proto_field_names)?;
            Ok(pb::ListJobsResponse { jobs: l.jobs.iter().map(pb::JobStatus::from).collect(), next_cursor: l.next_cursor.unwrap_or_default() })
        }
        .await;
        record("ListJobs", r)
    }

    async fn cancel_job(&self, req: Request<pb::CancelJobRequest>) -> Result<Response<pb::JobStatus>, Status> {
        let r = ops::cancel_job(&self.ctx, &req.into_inner().job_id).await.map(|j| pb::JobStatus::from(&j));
        record("CancelJob", r)
    }

    async fn delete_job(&self, req: Request<pb::DeleteJobRequest>) -> Result<Response<pb::DeleteJobResponse>, Status> {
        let r = ops::delete_job(&self.ctx, &req.into_inner().job_id).await.map(|j| pb::DeleteJobResponse { job: Some(pb::JobStatus::from(&j)) });
        record("DeleteJob", r)
    }

    async fn get_results(&self, req: Request<pb::GetResultsRequest>) -> Result<Response<pb::Results>, Status> {
        let id = req.into_inner().job_id;
        let r = ops::get_results(&self.ctx, &id).await.map(|v| pb::Results { job_id: id.clone(), results_json: v.to_string() });
        record("GetResults", r)
    }

    async fn get_grid_image(&self, req: Request<pb::GetResultsRequest>) -> Result<Response<pb::GridImage>, Status> {
        let id = req.into_inner().job_id;
        let r = ops::get_grid_png(&self.ctx, &id).await.map(|png| pb::GridImage { job_id: id.clone(), png });
        record("GetGridImage", r)
    }

    async fn get_grid_export(&self, req: Request<pb::GridExportRequest>) -> Result<Response<pb::GridExport>, Status> {
        use crate::export::Format;
        let r = req.into_inner();
        let format = match pb::GridFormat::try_from(r.format) {
            Ok(pb::GridFormat::Geotiff) => Format::GeoTiff,
            Ok(pb::GridFormat::EsriAscii) => Format::Asc,
            Ok(pb::GridFormat::Xyz) => Format::Xyz,
            _ => return record("GetGridExport", Err(ApiError::invalid("format", "required: GRID_FORMAT_GEOTIFF, GRID_FORMAT_ESRI_ASCII or GRID_FORMAT_XYZ"))),
        };
        let out = ops::get_grid_export(&self.ctx, &r.job_id, format).await.map(|data| pb::GridExport {
            job_id: r.job_id.clone(),
            file_name: format.file_name().into(),
            content_type: format.content_type().into(),
            data,
        });
        record("GetGridExport", out)
    }

    async fn get_grid_tile(&self, req: Request<pb::GridTileRequest>) -> Result<Response<pb::GridTile>, Status> {
        use crate::export::Format;
        let r = req.into_inner();
        let format = match pb::GridFormat::try_from(r.format) {
            Ok(pb::GridFormat::Unspecified) => None,
            Ok(pb::GridFormat::Geotiff) => Some(Format::GeoTiff),
            Ok(pb::GridFormat::EsriAscii) => Some(Format::Asc),
            Ok(pb::GridFormat::Xyz) => Some(Format::Xyz),
            Err(_) => return record("GetGridTile", Err(ApiError::invalid("format", "unknown GridFormat"))),
        };
        let t = crate::survey::TileRequest { col: r.col, row: r.row, size: r.size };
        let out = ops::get_grid_tile(&self.ctx, &r.job_id, t, format).await.map(|data| pb::GridTile {
            job_id: r.job_id.clone(),
            content_type: format.map_or("application/json", |f| f.content_type()).into(),
            data,
        });
        record("GetGridTile", out)
    }

    type WatchJobStream = EventStream;

    async fn watch_job(&self, req: Request<pb::WatchJobRequest>) -> Result<Response<Self::WatchJobStream>, Status> {
        let r = req.into_inner();
        let w = ops::watch_job(&self.ctx, &r.job_id, r.from_sequence, "from_sequence").await;
        let code = match &w {
            Ok(_) => "OK".to_string(),
            Err(e) => format!("{:?}", e.grpc_code()),
        };
        metrics::counter!("sdpgd_grpc_requests_total", "rpc" => "WatchJob", "code" => code).increment(1);
        match w.map_err(Status::from)? {
            ops::Watch::Events(rx) => {
                // An interrupted watch ends with UNAVAILABLE: resume after the last sequence received.
                let s = futures::StreamExt::map(tokio_stream::wrappers::ReceiverStream::new(rx), |w| match w {
                    ops::Watched::Event(e) => Ok(pb::JobEvent::from(&e)),
                    ops::Watched::Interrupted { reason } => Err(Status::unavailable(reason)),
                });
                Ok(Response::new(Box::pin(s) as EventStream))
            }
            ops::Watch::Ended(status) => {
                // Nothing remains: an empty stream that ends at once, the status in the metadata.
                let mut resp = Response::new(Box::pin(futures::stream::empty()) as EventStream);
                resp.metadata_mut().insert("x-job-status", tonic::metadata::MetadataValue::from_static(status.as_str()));
                Ok(resp)
            }
        }
    }

    async fn create_run(&self, req: Request<pb::CreateRunRequest>) -> Result<Response<pb::RunSummary>, Status> {
        let r = async {
            let r = req.into_inner();
            check_size(r.run_json.len(), self.ctx.config.max_body_bytes, "run_json")?;
            let run = from_json::<Run>(&r.run_json, "run_json")?;
            let s = ops::create_run(&self.ctx, run, r.open).await?;
            Ok(pb::RunSummary::from(&s))
        }
        .await;
        record("CreateRun", r)
    }

    async fn upload_run(&self, req: Request<Streaming<pb::UploadRunRequest>>) -> Result<Response<pb::RunSummary>, Status> {
        let mut stream = req.into_inner();
        let r = async {
            let first = stream
                .message()
                .await
                .map_err(|e| stream_error(e, "stream"))?
                .ok_or_else(|| ApiError::invalid("start", "the stream is empty; the first message must be `start`"))?;
            let id = match first.item {
                Some(pb::upload_run_request::Item::Start(s)) => {
                    if !s.run_id.is_empty() {
                        let r = ops::get_run(&self.ctx, &s.run_id).await?;
                        if r.status != RunState::Open {
                            return Err(ApiError::Conflict(format!("run {} is closed; it takes no more batches", r.id)));
                        }
                        r.id
                    } else {
                        let run = from_json::<Run>(&s.run_json, "start.run_json")?;
                        ops::create_run(&self.ctx, run, true).await?.id
                    }
                }
                _ => return Err(ApiError::invalid("start", "the first message must be `start`")),
            };
            let mut n = 0usize;
            while let Some(m) = stream.message().await.map_err(|e| stream_error(e, "stream"))? {
                n += 1;
                match m.item {
                    Some(pb::upload_run_request::Item::BatchJson(b)) => {
                        check_size(b.len(), self.ctx.config.max_body_bytes, &format!("batch_json[{n}]"))?;
                        let batch = from_json::<RunBatch>(&b, &format!("batch_json[{n}]"))?;
                        ops::append_run_batch(&self.ctx, &id, batch).await?;
                    }
                    _ => return Err(ApiError::invalid(format!("message[{n}]"), "only the first message may be `start`; the others are `batch_json`")),
                }
            }
            Ok(pb::RunSummary::from(&ops::close_run(&self.ctx, &id).await?))
        }
        .await;
        record("UploadRun", r)
    }

    async fn get_run(&self, req: Request<pb::GetRunRequest>) -> Result<Response<pb::RunData>, Status> {
        let r = ops::get_run_data(&self.ctx, &req.into_inner().id).await.and_then(|(s, run)| {
            Ok(pb::RunData {
                summary: Some(pb::RunSummary::from(&s)),
                run_json: serde_json::to_string(&run).map_err(|e| ApiError::Internal(e.to_string()))?,
            })
        });
        record("GetRun", r)
    }

    async fn list_runs(&self, req: Request<pb::ListRunsRequest>) -> Result<Response<pb::ListRunsResponse>, Status> {
        let r = req.into_inner();
        let r = ops::list_runs(&self.ctx, if r.limit == 0 { None } else { Some(r.limit as usize) }, opt(r.cursor))
            .await
            .map(|l| pb::ListRunsResponse { runs: l.runs.iter().map(pb::RunSummary::from).collect(), next_cursor: l.next_cursor.unwrap_or_default() });
        record("ListRuns", r)
    }

    async fn delete_run(&self, req: Request<pb::DeleteRunRequest>) -> Result<Response<pb::DeleteRunResponse>, Status> {
        let r = ops::delete_run(&self.ctx, &req.into_inner().id).await.map(|_| pb::DeleteRunResponse {});
        record("DeleteRun", r)
    }

    async fn set_run_model(&self, req: Request<pb::SetRunModelRequest>) -> Result<Response<pb::RunModel>, Status> {
        let r = req.into_inner();
        let r = async {
            let body = RunModelRequest::try_from(parse_json_text(r.request_json.as_bytes(), "request_json")?)?;
            let v = ops::set_run_model(&self.ctx, &r.run_id, body).await?;
            pb::RunModel::try_from(&v)
        }
        .await;
        record("SetRunModel", r)
    }

    async fn get_run_model(&self, req: Request<pb::GetRunRequest>) -> Result<Response<pb::RunModel>, Status> {
        let r = ops::get_run_model(&self.ctx, &req.into_inner().id).await.and_then(|v| pb::RunModel::try_from(&v));
        record("GetRunModel", r)
    }

    async fn delete_run_model(&self, req: Request<pb::GetRunRequest>) -> Result<Response<pb::RunSummary>, Status> {
        let r = ops::delete_run_model(&self.ctx, &req.into_inner().id).await.map(|s| pb::RunSummary::from(&s));
        record("DeleteRunModel", r)
    }

    async fn import_run(&self, req: Request<Streaming<pb::ImportRunChunk>>) -> Result<Response<pb::RunSummary>, Status> {
        let mut stream = req.into_inner();
        let limit = self.ctx.config.max_body_bytes;
        let r = async {
            let first = stream
                .message()
                .await
                .map_err(|e| stream_error(e, "stream"))?
                .ok_or_else(|| ApiError::invalid("options", "the stream is empty; the first message must be `options`"))?;
            let opts = match first.item {
                Some(pb::import_run_chunk::Item::Options(o)) => {
                    let mut v: Vec<(String, String)> = Vec::new();
                    if !o.name.is_empty() {
                        v.push(("name".into(), o.name));
                    }
                    if !o.format.is_empty() {
                        v.push(("format".into(), o.format));
                    }
                    if !o.profile.is_empty() {
                        v.push(("profile".into(), o.profile));
                    }
                    let mut topics: Vec<(String, String)> = o.topics.into_iter().collect();
                    topics.sort();
                    v.extend(topics);
                    v
                }
                _ => return Err(ApiError::invalid("options", "the first message must be `options`")),
            };
            let mut bytes = Vec::new();
            while let Some(m) = stream.message().await.map_err(|e| stream_error(e, "stream"))? {
                match m.item {
                    Some(pb::import_run_chunk::Item::Data(d)) => {
                        if bytes.len() + d.len() > limit {
                            return Err(ApiError::TooLarge { field: "data".into(), reason: format!("the file is over the limit of {limit} bytes") });
                        }
                        bytes.extend_from_slice(&d);
                    }
                    _ => return Err(ApiError::invalid("data", "only the first message may be `options`")),
                }
            }
            Ok(pb::RunSummary::from(&ops::import_run(&self.ctx, bytes, opts).await?))
        }
        .await;
        record("ImportRun", r)
    }
}

/// A request message over the transport limit is refused by tonic's decoder with OUT_OF_RANGE
/// before any handler runs; this response map (a layer on the gRPC server) makes it the
/// documented RESOURCE_EXHAUSTED with `x-field: message`, as the body-limit errors of the
/// handlers are.
pub fn over_limit_is_resource_exhausted<B>(mut resp: axum::http::Response<B>) -> axum::http::Response<B> {
    let h = resp.headers_mut();
    let out_of_range = h.get("grpc-status").is_some_and(|v| v.as_bytes() == b"11");
    let too_large = h
        .get("grpc-message")
        .and_then(|v| v.to_str().ok())
        .is_some_and(|m| m.replace("%20", " ").contains("message length too large"));
    if out_of_range && too_large {
        h.insert("grpc-status", axum::http::HeaderValue::from_static("8"));
        h.insert("x-field", axum::http::HeaderValue::from_static("message"));
    }
    resp
}

/// A client-stream item that could not be read: over the transport limit (RESOURCE_EXHAUSTED,
/// as [`over_limit_is_resource_exhausted`]) or broken.
fn stream_error(e: Status, field: &str) -> ApiError {
    if e.code() == tonic::Code::OutOfRange {
        ApiError::TooLarge { field: field.into(), reason: e.message().to_string() }
    } else {
        ApiError::invalid(field, e.message().to_string())
    }
}

/// The bearer-token check of every sdpgd rpc (health and reflection stay open).
pub fn auth_interceptor(token: Option<String>) -> impl Fn(Request<()>) -> Result<Request<()>, Status> + Clone {
    move |req: Request<()>| {
        if let Some(t) = &token {
            let ok = req
                .metadata()
                .get("authorization")
                .and_then(|v| v.to_str().ok())
                .and_then(crate::rest::bearer_token)
                .is_some_and(|v| crate::rest::constant_time_eq(v.as_bytes(), t.as_bytes()));
            if !ok {
                return Err(Status::from(ApiError::Unauthenticated));
            }
        }
        Ok(req)
    }
}
