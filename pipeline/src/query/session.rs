//! The SQL session of an opened output: statements run, their schemas and plans, the
//! tables and their columns, and errors that list them.

use super::{Dataset, QueryError, TableInfo};
use arrow_array::RecordBatch;
use arrow_array::cast::AsArray;
use arrow_schema::{DataType, Schema};
use datafusion::error::DataFusionError;

impl Dataset {
    /// Runs one statement and collects its result.
    pub fn sql(&self, query: &str) -> Result<Vec<RecordBatch>, QueryError> {
        let result = self.runtime.block_on(async { self.ctx.sql(query).await?.collect().await });
        result.map_err(|e| self.explain_error(e))
    }

    /// The schema a statement would produce (planning only).
    pub fn schema(&self, query: &str) -> Result<Schema, QueryError> {
        let result = self.runtime.block_on(async { self.ctx.sql(query).await });
        Ok(result.map_err(|e| self.explain_error(e))?.schema().as_arrow().clone())
    }

    /// The logical and physical plans of a statement (EXPLAIN).
    pub fn explain(&self, query: &str) -> Result<String, QueryError> {
        let batches = self.sql(&format!("EXPLAIN {query}"))?;
        let mut out = String::new();
        for b in &batches {
            let (kind, plan) = (b.column(0).as_string::<i32>(), b.column(1).as_string::<i32>());
            for i in 0..b.num_rows() {
                out.push_str(&format!("{}:\n{}\n\n", kind.value(i), plan.value(i)));
            }
        }
        Ok(out)
    }

    /// The registered tables' names, sorted.
    pub fn table_names(&self) -> Vec<String> {
        let mut names: Vec<String> = self
            .ctx
            .catalog("datafusion")
            .and_then(|c| c.schema("public"))
            .map(|s| s.table_names())
            .unwrap_or_default();
        names.sort();
        names
    }

    /// Tables and their columns.
    pub fn tables(&self) -> Vec<TableInfo> {
        self.table_names()
            .into_iter()
            .filter_map(|name| {
                let query = format!("SELECT * FROM \"{name}\" LIMIT 0");
                let frame = self.runtime.block_on(async { self.ctx.sql(&query).await }).ok()?;
                let schema = frame.schema().as_arrow().clone();
                let columns = schema.fields().iter().map(|f| (f.name().clone(), short_type(f.data_type()))).collect();
                Some(TableInfo { name, columns })
            })
            .collect()
    }

    /// A readable listing of [`tables`](Self::tables).
    pub fn tables_text(&self) -> String {
        self.tables()
            .iter()
            .map(|t| {
                let cols: Vec<String> = t.columns.iter().map(|(n, ty)| format!("{n} {ty}")).collect();
                format!("  {}: {}", t.name, cols.join(", "))
            })
            .collect::<Vec<_>>()
            .join("\n")
    }

    /// DataFusion's error as it is; for an unknown name, the tables and columns after it.
    fn explain_error(&self, e: DataFusionError) -> QueryError {
        let message = e.to_string();
        let unknown =
            ["No field named", "not found", "Invalid function", "Unknown"].iter().any(|k| message.contains(k));
        if unknown {
            QueryError::DataFusion { message: format!("{message}\n\ntables and columns:\n{}", self.tables_text()) }
        } else {
            QueryError::DataFusion { message }
        }
    }
}

fn short_type(t: &DataType) -> String {
    match t {
        DataType::FixedSizeList(item, n) => format!("{}[{n}]", short_type(item.data_type())),
        DataType::List(item) | DataType::LargeList(item) => format!("{}[]", short_type(item.data_type())),
        DataType::Dictionary(_, v) => short_type(v),
        other => other.to_string(),
    }
}
